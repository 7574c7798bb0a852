"""Cached, resumable pipeline stages.

A stage is a named step with a JSON-able configuration, the fingerprints of the stages it
builds on, and the paths it writes. Its record `<run>/stages/<name>.json` is written only once
the stage has finished; a later run skips a stage whose record carries the same fingerprint.
A changed configuration (or a changed upstream stage) changes the fingerprint, so that stage
and every stage after it run again, from scratch: their old outputs are deleted first.
A stage that was interrupted left a `.pending` record with its fingerprint: the next run with
the same configuration resumes it (collection, annotation and training all resume from their
own partial outputs) instead of starting over.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from anytraj.atomic import write_json_atomic

# The layout of what `fingerprint` hashes. Bump it with any change that moves configuration between stages or
# fields, or renames them: every fingerprint changes with it, and entries stored under another schema are named
# as such (ResultsStore.schema_mismatches, the report's notes) instead of being silently orphaned. Schema 1 is
# hashed without the field, so the entries committed before it existed stay current.
FINGERPRINT_SCHEMA = 1


def fingerprint(name: str, config: dict[str, Any], upstream: list[str], schema: int = FINGERPRINT_SCHEMA) -> str:
    """Hash of what a stage's output depends on: its name, its configuration and its inputs' fingerprints."""
    payload: dict[str, Any] = {"name": name, "config": config, "upstream": upstream}
    if schema != 1:
        payload["schema"] = schema
    blob = json.dumps(payload, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


@dataclass
class StageRecord:
    name: str
    fingerprint: str
    seconds: float  # wall time of the run that produced the outputs
    skipped: bool  # True when this run found the outputs cached (or restored them from a results folder)
    source: str = ""  # "results" when restored from a results folder


class StageRunner:
    """Runs stages in order under `run_dir`, skipping finished ones and resuming interrupted ones."""

    def __init__(self, run_dir: str | Path, log: Callable[[str], None] = print) -> None:
        self.run_dir = Path(run_dir)
        self.records: list[StageRecord] = []
        self.log = log

    def record_path(self, name: str, pending: bool = False) -> Path:
        return self.run_dir / "stages" / (name.replace("/", "__") + (".pending.json" if pending else ".json"))

    def run(
        self,
        name: str,
        config: dict[str, Any],
        outputs: list[Path],
        fn: Callable[[bool], Any],
        upstream: list[str] = (),
    ) -> str:
        """Run `fn(resume)` unless finished with this config; returns the stage's fingerprint.

        `outputs` are deleted before a fresh (not resumed) run, so nothing stale survives a config change."""
        fp = fingerprint(name, config, list(upstream))
        done, pending = self.record_path(name), self.record_path(name, pending=True)
        previous = _read(done)
        if previous and previous.get("fingerprint") == fp:
            self.records.append(
                StageRecord(
                    name, fp, float(previous.get("seconds", 0.0)), skipped=True, source=previous.get("source", "")
                )
            )
            self.log(f"[{name}] cached ({previous.get('finished', '?')})")
            return fp
        resume = (_read(pending) or {}).get("fingerprint") == fp
        if not resume:
            if previous:
                self.log(f"[{name}] configuration changed: running it again")
            for path in outputs:
                _remove(path)
        done.unlink(missing_ok=True)
        # the outputs, relative to the run folder, so that the partial stage can be carried to another machine
        relative = [_relative(Path(path), self.run_dir) for path in outputs]
        write_json_atomic(pending, {"name": name, "fingerprint": fp, "config": config, "outputs": relative})
        self.log(f"[{name}] {'resuming' if resume else 'running'}")
        start = time.perf_counter()
        fn(resume)
        seconds = time.perf_counter() - start
        finished = datetime.now(UTC).isoformat(timespec="seconds")
        write_json_atomic(
            done, {"name": name, "fingerprint": fp, "config": config, "seconds": seconds, "finished": finished}
        )
        pending.unlink(missing_ok=True)
        self.records.append(StageRecord(name, fp, seconds, skipped=False))
        minutes, secs = divmod(round(seconds), 60)
        self.log(f"[{name}] done in {f'{minutes} min {secs} s' if minutes else f'{secs} s'}")
        return fp

    def is_done(self, name: str, fp: str) -> bool:
        """Whether the stage's finished record carries this fingerprint."""
        return (_read(self.record_path(name)) or {}).get("fingerprint") == fp

    def record_restored(self, name: str, config: dict[str, Any], fp: str, seconds: float = 0.0) -> str:
        """Mark a stage finished whose outputs were copied from a results folder instead of computed."""
        finished = datetime.now(UTC).isoformat(timespec="seconds")
        write_json_atomic(
            self.record_path(name),
            {
                "name": name,
                "fingerprint": fp,
                "config": config,
                "seconds": seconds,
                "finished": finished,
                "source": "results",
            },
        )
        self.record_path(name, pending=True).unlink(missing_ok=True)
        self.records.append(StageRecord(name, fp, seconds, skipped=True, source="results"))
        self.log(f"[{name}] restored from the results folder")
        return fp

    def stage_times(self) -> list[dict[str, Any]]:
        return [{"name": r.name, "seconds": r.seconds, "skipped": r.skipped, "source": r.source} for r in self.records]


def _relative(path: Path, root: Path) -> str:
    """`path` relative to `root` when under it (POSIX separators), else absolute."""
    try:
        return path.resolve().relative_to(root.resolve()).as_posix()
    except ValueError:
        return str(path.resolve())


def _read(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return None  # a torn record counts as none: the stage runs again


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    else:
        path.unlink(missing_ok=True)
