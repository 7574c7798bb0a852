"""Worker processes end when their parent dies, however it dies (`kill -9` included).

The end-to-end checks SIGKILL a real `anytraj collect --workers 2` / `anytraj annotate --workers 2`
once it has written a part file, then check through /proc that none of its workers lives on or
writes another part, and that rerunning the same command resumes to the file an uninterrupted
run writes. Linux only (/proc).
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

pytestmark = [pytest.mark.e2e, pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")]

ENV = {**os.environ, "MUJOCO_GL": "egl", "HF_HUB_OFFLINE": "1"}
COLLECT_ARGS = ["--tasks", "reach,button-press-topdown", "--episodes-per-task", "6", "--labeled-per-task", "1",
                "--image-size", "64", "--workers", "2", "--quiet"]  # fmt: skip
ANNOTATE_ARGS = ["--grid-size", "8", "--num-points", "48", "--workers", "2", "--quiet"]


# ----------------------------------------------------------------------------- /proc helpers


def _stat(pid: int) -> tuple[str, int] | None:
    """(state letter, ppid) of a process, None when it is gone."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except (FileNotFoundError, ProcessLookupError):
        return None
    fields = text.rpartition(")")[2].split()  # after "pid (comm)", which may hold spaces
    return fields[0], int(fields[1])


def _alive(pid: int) -> bool:
    stat = _stat(pid)
    return stat is not None and stat[0] not in ("Z", "X")  # a zombie has ended (it only awaits reaping)


def _children(parent: int) -> dict[int, str]:
    """{pid: cmdline} of the live children of `parent` (no /proc/<pid>/task/*/children here: scan)."""
    found = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit() and (stat := _stat(int(entry.name))) is not None and stat[1] == parent:
            with contextlib.suppress(FileNotFoundError, ProcessLookupError):  # it ended meanwhile
                found[int(entry.name)] = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode()
    return found


def _wait_for(condition, timeout: float, what: str, interval: float = 0.05):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if value := condition():
            return value
        time.sleep(interval)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def _run(args: list[str], cwd: Path) -> None:
    done = subprocess.run([sys.executable, "-m", "anytraj.cli", *args], cwd=cwd, env=ENV, capture_output=True,
                          text=True, timeout=120)  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]


def _kill_once_a_part_exists(args: list[str], parts: Path, cwd: Path) -> None:
    """Start `anytraj <args>` in its own process group, SIGKILL the parent alone once `parts` holds a
    finished part, then check that every worker it had is gone within 5 s and that no part appears
    in the 3 s after."""
    proc = subprocess.Popen([sys.executable, "-m", "anytraj.cli", *args], cwd=cwd, env=ENV,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)  # fmt: skip
    workers: dict[int, str] = {}
    try:

        def a_part_written() -> list[Path]:
            assert proc.poll() is None, f"the run ended before the kill: {proc.stderr.read().decode()[-3000:]}"
            workers.update(_children(proc.pid))
            return sorted(parts.glob("*.h5"))

        _wait_for(a_part_written, 90, f"a part file in {parts}")
        workers.update(_children(proc.pid))
        spawned = {p: c for p, c in workers.items() if "multiprocessing.spawn" in c}
        assert len(spawned) == 2, f"expected 2 spawned workers of {proc.pid}, found {workers}"
        os.kill(proc.pid, signal.SIGKILL)  # the parent only: the workers are in its group, not signalled
        proc.wait(timeout=10)
        _wait_for(lambda: not [p for p in workers if _alive(p)], 5, f"the workers {workers} to end")
        before = sorted(p.name for p in parts.iterdir())
        time.sleep(3)
        assert sorted(p.name for p in parts.iterdir()) == before, "a part was written after the parent died"
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        for pid in workers:  # never leave one behind, even when an assertion failed
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)
        proc.stderr.close()


def _h5_digest(path: Path) -> dict[str, tuple]:
    """Every group's and dataset's attributes, and every dataset's dtype, shape and bytes (hashed)."""
    out: dict[str, tuple] = {}

    def attrs(obj) -> tuple:
        return tuple(sorted((k, np.asarray(v).tobytes()) for k, v in obj.attrs.items()))

    def visit(name: str, obj) -> None:
        if isinstance(obj, h5py.Dataset):
            data = np.ascontiguousarray(obj[()])
            out[name] = (str(obj.dtype), obj.shape, hashlib.sha256(data.tobytes()).hexdigest(), attrs(obj))
        else:
            out[name] = ("group", attrs(obj))

    with h5py.File(path, "r") as f:
        out["/"] = ("group", attrs(f))
        f.visititems(visit)
    return out


# ----------------------------------------------------------------------------- end to end


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Path:
    """An uninterrupted `anytraj collect` of 2 tasks x 6 episodes at 64 px."""
    folder = tmp_path_factory.mktemp("reference")
    _run(["collect", *COLLECT_ARGS, "--out", str(folder / "data.h5")], folder)
    return folder / "data.h5"


@pytest.mark.e2e
def test_killed_collect_leaves_no_worker_and_resumes_to_the_same_dataset(tmp_path, reference):
    out = tmp_path / "data.h5"
    args = ["collect", *COLLECT_ARGS, "--out", str(out)]
    _kill_once_a_part_exists(args, tmp_path / "data.h5.parts", tmp_path)
    assert not out.exists()

    _run(args, tmp_path)  # resumes from the parts left behind
    assert not (tmp_path / "data.h5.parts").exists()
    assert _h5_digest(out) == _h5_digest(reference)


@pytest.mark.e2e
def test_killed_annotate_leaves_no_worker_and_resumes(tmp_path, tiny_dataset):
    """On the session's 4-episode dataset (that a resumed annotation equals an uninterrupted one,
    tests/test_annotate.py checks)."""
    out = tmp_path / "data.tracks.h5"
    args = ["annotate", tiny_dataset, *ANNOTATE_ARGS, "--out", str(out)]
    _kill_once_a_part_exists(args, tmp_path / "data.tracks.h5.parts", tmp_path)
    assert not out.exists()

    _run(args, tmp_path)  # resumes past whatever the killed workers left in the parts folder
    assert not (tmp_path / "data.tracks.h5.parts").exists()
    with h5py.File(out, "r") as f, h5py.File(tiny_dataset, "r") as source:
        assert sorted(f["data"]) == sorted(source["data"])


# ----------------------------------------------------------------------------- the pool itself

# A parent that starts a worker_pool on a thread other than the main one (so without the Linux
# parent-death signal: the getppid() poll alone must end the worker), lets that thread end while
# the pool lives, prints the worker's pid and a result computed after the thread ended, then blocks.
_THREAD_PARENT = textwrap.dedent(
    """
    import os, sys, threading, time
    from anytraj.workers import worker_pool

    holder = {}

    def start():
        pool = worker_pool(1)
        holder["pool"], holder["future"] = pool, pool.submit(os.getpid)
        holder["slow"] = pool.submit(time.sleep, 1.0)

    t = threading.Thread(target=start)
    t.start()
    t.join()  # the thread that spawned the worker has ended
    pid = holder["future"].result(timeout=60)
    holder["slow"].result(timeout=60)  # the worker outlived its spawning thread
    print(pid, holder["pool"].submit(os.getpid).result(timeout=60), flush=True)
    holder["pool"].submit(time.sleep, 600)
    time.sleep(600)
    """
)


def test_a_pool_made_off_the_main_thread_keeps_its_worker_and_the_poll_ends_it(tmp_path):
    proc = subprocess.Popen([sys.executable, "-c", _THREAD_PARENT], env=ENV, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)  # fmt: skip
    worker = None
    try:
        line = proc.stdout.readline().split()
        assert len(line) == 2, proc.stderr.read()
        worker = int(line[0])
        assert int(line[1]) == worker and _alive(worker)  # same worker, still serving after its thread ended
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
        _wait_for(lambda: not _alive(worker), 5, f"worker {worker} to notice its parent died")
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        if worker is not None and _alive(worker):
            os.kill(worker, signal.SIGKILL)
        proc.stdout.close()
        proc.stderr.close()


def test_init_worker_exits_at_once_when_the_parent_is_already_gone():
    code = "import os; from anytraj.workers import init_worker; init_worker(os.getppid() + 1, True); print('ran on')"
    done = subprocess.run([sys.executable, "-c", code], env=ENV, capture_output=True, text=True, timeout=60)
    assert done.returncode == 70 and "ran on" not in done.stdout


def test_a_worker_cache_keeps_the_most_recent_values_and_closes_the_rest():
    from anytraj.workers import WorkerCache

    closed, made = [], []
    cache = WorkerCache(size=2, close=closed.append)

    def make(key):
        made.append(key)
        return f"value {key}"

    assert cache.get("a", lambda: make("a")) == "value a"
    cache.get("b", lambda: make("b"))
    assert cache.get("a", lambda: make("a")) == "value a" and made == ["a", "b"]  # held: not made again
    cache.get("c", lambda: make("c"))  # "b" is now the least recently used
    assert closed == ["value b"] and "a" in cache and "c" in cache and "b" not in cache
    cache.clear()
    assert sorted(closed) == ["value a", "value b", "value c"] and len(cache) == 0
    with pytest.raises(ValueError, match="size must be >= 1"):
        WorkerCache(size=0)
