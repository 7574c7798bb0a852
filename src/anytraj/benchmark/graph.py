"""The stage graph: a `Step` is a named, fingerprinted unit of work with its upstream steps; the `Graph` runs
one on demand (skipped when its record is current, restored from a results folder, else run after its upstream)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from anytraj.benchmark.carry import carry_in, drop_carried
from anytraj.benchmark.claims import claim
from anytraj.benchmark.stages import StageRunner, fingerprint


@dataclass
class Step:
    """One stage of the graph: what `StageRunner.run` needs, the steps it builds on, and how to
    restore its outputs from a results folder instead of computing them."""

    name: str
    config: dict[str, Any]
    upstream: list[Step]
    outputs: list[Path]
    fn: Callable[[bool], None]
    restore: Callable[[], bool] | None = None  # copies stored outputs in; True when it did
    # Made under a claim on the results folder (benchmark/claims.py): a stage that stores what it makes there,
    # so that two runs sharing the folder make it once.
    claim: bool = False
    fp: str = ""

    def __post_init__(self) -> None:
        self.fp = fingerprint(self.name, self.config, [u.fp for u in self.upstream])


class Graph:
    """Runs steps on demand: a step whose record is current is skipped without touching its
    upstream; one that a results folder holds is restored; anything else runs after its upstream."""

    def __init__(self, runner: StageRunner, claims: Path | None = None) -> None:
        self.runner = runner
        # the results folder: whose claims `claim` steps are made under, and where stages carried from another
        # machine wait (benchmark/carry.py)
        self.claims = claims
        self._seen: set[str] = set()

    def ensure(self, step: Step) -> None:
        if step.name in self._seen:
            return
        done = self.runner.is_done(step.name, step.fp)
        if not done and step.claim and self.claims is not None:
            with claim(self.claims, f"{step.name}-{step.fp}", self.runner.log):  # another run may be making it
                self._make(step, done)
        else:
            self._make(step, done)
        self._seen.add(step.name)

    def _make(self, step: Step, done: bool) -> None:
        if not done and step.restore is not None and step.restore():
            self.runner.record_restored(step.name, step.config, step.fp)
            return
        if not done:
            for upstream in step.upstream:
                self.ensure(upstream)
            if self.claims is not None:  # a partial run another machine left in the results folder resumes here
                carry_in(self.runner, self.claims, step.name, step.fp)
        self.runner.run(step.name, step.config, step.outputs, step.fn, [u.fp for u in step.upstream])
        if not done and self.claims is not None:
            drop_carried(self.claims, step.name)


def noop(resume: bool) -> None:
    pass
