"""A stage interrupted on one machine resumes on another from what the results folder carries (benchmark/carry.py)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from anytraj.benchmark.carry import CARRY_DIR, MAX_CARRIED_BYTES, carried_dir, carry_out
from anytraj.benchmark.graph import Graph, Step
from anytraj.benchmark.stages import StageRunner
from anytraj.cli import main


class MachineTakenBackError(Exception):
    pass


def _counting_step(run_dir: Path, calls: list[tuple[bool, int]], stop_at: int | None) -> Step:
    """A stage that counts to 6 in its own folder, one line per step, resuming from its last line; it raises
    when it reaches `stop_at` (a machine taken back mid-run)."""
    folder = run_dir / "counter"

    def run(resume: bool) -> None:
        log = folder / "counts.txt"
        done = len(log.read_text().split()) if resume and log.exists() else 0
        calls.append((resume, done))
        folder.mkdir(parents=True, exist_ok=True)
        for i in range(done, 6):
            if i == stop_at:
                raise MachineTakenBackError
            with log.open("a") as f:
                f.write(f"{i}\n")

    return Step("counter", {"to": 6}, [], [folder], run, claim=True)


def test_a_stage_cut_short_resumes_on_another_machine_and_its_carried_copy_goes(tmp_path):
    results = tmp_path / "results"
    first, second = tmp_path / "machine1", tmp_path / "machine2"
    calls: list[tuple[bool, int]] = []
    with pytest.raises(MachineTakenBackError):
        Graph(StageRunner(first, log=lambda m: None), claims=results).ensure(_counting_step(first, calls, stop_at=4))
    record = json.loads((first / "stages" / "counter.pending.json").read_text())
    assert record["outputs"] == ["counter"]  # relative to the run folder: movable
    assert carry_out(first, results, log=lambda m: None) == ["counter"]
    assert (carried_dir(results, "counter") / "files" / "counter" / "counts.txt").read_text().split() == list("0123")

    # another machine: an empty run folder, the committed results folder
    Graph(StageRunner(second, log=lambda m: None), claims=results).ensure(_counting_step(second, calls, stop_at=None))
    assert calls == [(False, 0), (True, 4)]  # resumed at 4, not started over
    assert (second / "counter" / "counts.txt").read_text().split() == list("012345")
    assert not carried_dir(results, "counter").exists()  # finished: nothing left in progress


def test_a_changed_configuration_does_not_resume_a_carried_stage(tmp_path):
    results, first, second = tmp_path / "results", tmp_path / "m1", tmp_path / "m2"
    calls: list[tuple[bool, int]] = []
    with pytest.raises(MachineTakenBackError):
        Graph(StageRunner(first, log=lambda m: None), claims=results).ensure(_counting_step(first, calls, stop_at=2))
    carry_out(first, results, log=lambda m: None)
    other = _counting_step(second, calls, stop_at=None)
    other = Step(other.name, {"to": 7}, [], other.outputs, other.fn, claim=True)  # another fingerprint
    Graph(StageRunner(second, log=lambda m: None), claims=results).ensure(other)
    assert calls[-1] == (False, 0)


def test_carry_leaves_out_big_and_unwritten_stages_and_the_command_checks_its_folder(tmp_path, capsys, monkeypatch):
    import anytraj.benchmark.carry as carry

    runner = StageRunner(tmp_path / "run", log=lambda m: None)
    with pytest.raises(MachineTakenBackError):

        def big(resume: bool) -> None:
            (tmp_path / "run" / "data").mkdir(parents=True)
            (tmp_path / "run" / "data" / "episodes.h5").write_bytes(b"x" * 2048)
            raise MachineTakenBackError

        runner.run("collect", {}, [tmp_path / "run" / "data"], big)
    monkeypatch.setattr(carry, "MAX_CARRIED_BYTES", 1024)
    said: list[str] = []
    assert carry.carry_out(tmp_path / "run", tmp_path / "results", log=said.append) == []
    assert "made again" in said[0] and not (tmp_path / "results" / CARRY_DIR).exists()
    assert MAX_CARRIED_BYTES > 32 * 2**20  # a small policy's run folder fits
    assert main(["carry", str(tmp_path / "results"), "--results", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("anytraj carry: error:") and "holds no stages/ folder" in err
