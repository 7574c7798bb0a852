"""Atomic writes: every file and folder the project writes goes through here (layer 0).

    with atomic_file(out) as tmp:      # any writer: h5py, numpy, imageio, matplotlib, ...
        write_everything_to(tmp)
    write_json_atomic(path, obj)       # the small ones
    with atomic_folder(checkpoint) as tmp: ...

A reader never sees half a file: the content goes to `.<name>.tmp-<pid>-<id>` beside the target
(same file system, so the rename is atomic; with the target's suffix appended for writers that
choose their format by it), is flushed to disk, then renamed over the target. An error removes the
temporary and leaves the target as it was. A kill (SIGKILL, power loss) can leave the temporary:
`remove_stale_temporaries` clears what no live process is writing.
"""

from __future__ import annotations

import json
import os
import shutil
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any


def tmp_sibling(path: str | Path, keep_suffix: bool = False) -> Path:
    """`.<name>.tmp-<pid>-<id>` beside `path`: where an atomic write of `path` goes first. `keep_suffix`
    appends `path`'s suffix, for writers that choose the format by it or add it (np.savez, ffmpeg); without
    it no `*.h5` or `*.npz` pattern matches a half-written file."""
    path = Path(path)
    return path.parent / f".{path.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}{path.suffix if keep_suffix else ''}"


def writer_pid(tmp: str | Path) -> int | None:
    """The pid in a `tmp_sibling` / `atomic_folder` temporary's name, or None when it holds none."""
    _, sep, rest = Path(tmp).name.rpartition(".tmp-")
    pid = rest.split("-")[0]
    return int(pid) if sep and pid.isdigit() else None


def is_stale(tmp: str | Path) -> bool:
    """Whether no other live process can be writing the temporary `tmp` (this process's own pid counts as
    dead: a reused pid must not protect an old leftover, so ask only before this process writes there)."""
    pid = writer_pid(tmp)
    return pid is None or pid == os.getpid() or not pid_alive(pid)


def fsync_file(path: str | Path) -> None:
    with open(path, "rb") as f:
        os.fsync(f.fileno())


@contextmanager
def atomic_file(path: str | Path, *, keep_suffix: bool = False, fsync: bool = True) -> Iterator[Path]:
    """Yield a temporary path beside `path` to write; on success it replaces `path`, on error it is removed.

    The parent folder is created. `keep_suffix`: see `tmp_sibling`. `fsync=False` skips flushing to disk."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = tmp_sibling(path, keep_suffix)
    try:
        yield tmp
        if fsync:
            fsync_file(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_bytes_atomic(path: str | Path, data: bytes) -> Path:
    with atomic_file(path) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def write_text_atomic(path: str | Path, text: str) -> Path:
    return write_bytes_atomic(path, text.encode("utf-8"))


def write_json_atomic(path: str | Path, obj: Any, **dump_options: Any) -> Path:
    """json.dumps(obj, indent=1, **dump_options), written atomically."""
    return write_text_atomic(path, json.dumps(obj, **{"indent": 1, **dump_options}))


@contextmanager
def atomic_folder(path: str | Path) -> Iterator[Path]:
    """Yield a temporary sibling folder to fill; on success it replaces `path`, on error it is removed.

    POSIX cannot rename a folder over a non-empty one, so an existing folder is first moved
    to `.<name>.old` and deleted after the swap: a crash between the two renames leaves the
    previous folder complete under `.<name>.old` (`remove_stale_temporaries` puts it back), never a
    partial one under `<name>`.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = tmp_sibling(path)
    tmp.mkdir()
    try:
        yield tmp
        replace_folder(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def replace_folder(finished: str | Path, path: str | Path) -> None:
    """Move the complete folder `finished` to `path`; an existing `path` is removed only after the swap."""
    finished, path = Path(finished), Path(path)
    if not path.exists():
        os.replace(finished, path)
        return
    old = path.parent / f".{path.name}.old"
    shutil.rmtree(old, ignore_errors=True)
    os.replace(path, old)
    os.replace(finished, path)
    shutil.rmtree(old, ignore_errors=True)


def copy_folder(source: str | Path, target: str | Path) -> None:
    """Replace `target` by a copy of folder `source`, atomically."""
    with atomic_folder(target) as tmp:
        shutil.copytree(source, tmp, dirs_exist_ok=True)


def pid_alive(pid: int) -> bool:
    """Whether process `pid` of this host is alive (another user's counts as alive)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's live process
        return True
    except OSError:  # e.g. a pid beyond the system's range
        return False
    return True


def remove_stale_temporaries(folder: str | Path, names: tuple[str, ...] | list[str]) -> list[Path]:
    """Clean up what an atomic write killed mid-way (SIGKILL, power loss) left beside `folder/<name>`.

    `.<name>.tmp-<pid>-<id>` (a folder or file being written) is removed unless process <pid> is
    alive; this process's own pid counts as dead, as a reused pid must not protect an old leftover,
    so call this only before this process writes there. `.<name>.old` (where `atomic_folder` parks
    the previous folder during its swap) is removed when `<name>` exists, and otherwise renamed back
    to `<name>`: it is complete, and it is all that is left. Returns the paths removed or restored.
    """
    folder = Path(folder)
    if not folder.is_dir():
        return []
    touched = []
    for name in names:
        prefix = f".{name}.tmp-"
        for entry in folder.iterdir():
            if not entry.name.startswith(prefix) or not is_stale(entry):
                continue  # not ours, or another live process may still be writing it
            if entry.is_dir() and not entry.is_symlink():
                shutil.rmtree(entry, ignore_errors=True)
            else:
                entry.unlink(missing_ok=True)
            touched.append(entry)
        old = folder / f".{name}.old"
        if old.is_dir():
            if (folder / name).exists():
                shutil.rmtree(old, ignore_errors=True)
            else:
                os.replace(old, folder / name)
            touched.append(old)
    return touched
