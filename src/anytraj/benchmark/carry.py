"""Stages carried between machines: an interrupted stage's partial outputs kept in the results folder.

A converged stage (a track transformer trained until its held-out loss stops improving) can take longer than a
machine is lent for. Its run folder resumes it on the same machine (stages.py), but the next machine starts
with only what was committed. `carry_out` copies every interrupted (pending) stage of a run folder, its
record and its outputs (the training run folder with its resume point), into the results folder's
`in_progress/<stage>/`; a later run of the same configuration anywhere finds it there (`carry_in`, called by
the graph before it runs a stage), puts it back and resumes where the first machine stopped. Once the stage
has finished, its carried copy is removed (`drop_carried`).

Data stages (collection, annotation) are never carried: they are deterministic and made again, and too big to
commit (a stage's outputs above `MAX_CARRIED_BYTES` are left out, with a line saying so).

    in_progress/<stage>/pending.json     the pending record (name, fingerprint, config, outputs)
    in_progress/<stage>/files/<path>     each output, at its path under the run folder
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from anytraj.atomic import atomic_folder, copy_folder, write_json_atomic
from anytraj.benchmark.stages import StageRunner
from anytraj.benchmark.store import read_json

CARRY_DIR = "in_progress"
# The largest stage carried: a small policy's or track transformer's run folder (best/, last/, resume/ with its
# optimizer state) is 10-25 MB; a paper preset's or a dataset is too big to commit.
MAX_CARRIED_BYTES = 64 * 2**20
PENDING_FILE, FILES_DIR = "pending.json", "files"


def carried_dir(results: Path, name: str) -> Path:
    return Path(results) / CARRY_DIR / name.replace("/", "__")


def carry_out(run_dir: str | Path, results: str | Path, log=print) -> list[str]:
    """Copy every pending stage of `run_dir` (with its outputs) into `results`/in_progress/; returns the stages
    carried. Run it while the benchmark is stopped (ended or paused): a training run writes its resume point
    while it runs."""
    run_dir, results = Path(run_dir), Path(results)
    carried = []
    for record_path in sorted((run_dir / "stages").glob("*.pending.json")):
        record = json.loads(record_path.read_text())
        name, outputs = record["name"], record.get("outputs")
        if outputs is None:
            log(f"[{name}] not carried: its pending record predates the outputs list (run it once more first)")
            continue
        paths = [run_dir / out for out in outputs]
        outside = [out for out in outputs if Path(out).is_absolute() or ".." in Path(out).parts]
        size = sum(_size(p) for p in paths)
        if outside:
            log(f"[{name}] not carried: outputs outside the run folder {outside}")
            continue
        if size > MAX_CARRIED_BYTES:
            log(
                f"[{name}] not carried: {size / 2**20:.0f} MB of outputs (> {MAX_CARRIED_BYTES / 2**20:.0f} MB: made again)"
            )
            continue
        if not any(p.exists() for p in paths):
            log(f"[{name}] not carried: nothing written yet")
            continue
        with atomic_folder(carried_dir(results, name)) as tmp:
            for out, path in zip(outputs, paths, strict=True):
                if path.is_dir():
                    shutil.copytree(path, tmp / FILES_DIR / out)
                elif path.exists():
                    (tmp / FILES_DIR / out).parent.mkdir(parents=True, exist_ok=True)
                    shutil.copy2(path, tmp / FILES_DIR / out)
            write_json_atomic(tmp / PENDING_FILE, record)
        log(f"[{name}] carried to {carried_dir(results, name)} ({size / 2**20:.1f} MB)")
        carried.append(name)
    return carried


def carry_in(runner: StageRunner, results: Path, name: str, fp: str) -> bool:
    """Put a carried copy of stage `name` with fingerprint `fp` back into `runner`'s run folder, with its pending
    record, so that the stage resumes; True when it did. A run folder already resuming that stage keeps its own."""
    folder = carried_dir(results, name)
    record = read_json(folder / PENDING_FILE)
    if record is None or record.get("fingerprint") != fp:
        return False
    pending = runner.record_path(name, pending=True)
    if (read_json(pending) or {}).get("fingerprint") == fp:
        return False  # this machine's own partial run is at least as far
    for out in record.get("outputs", []):
        source, target = folder / FILES_DIR / out, runner.run_dir / out
        if source.is_dir():
            copy_folder(source, target)
        elif source.exists():
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(source, target)
    write_json_atomic(pending, record)
    runner.log(f"[{name}] carried in from {folder}: resuming where another machine stopped")
    return True


def drop_carried(results: Path, name: str) -> None:
    """Remove the carried copy of a stage that has finished (its entry or upstream record holds what counts)."""
    shutil.rmtree(carried_dir(results, name), ignore_errors=True)


def _size(path: Path) -> int:
    if path.is_file():
        return path.stat().st_size
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file()) if path.is_dir() else 0
