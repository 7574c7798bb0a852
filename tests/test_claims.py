"""Claims on a results folder: one holder at a time across processes, released on any exit, taken over
from a dead holder, waited for (and named) when held by another host."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time

import pytest

from anytraj.benchmark.claims import claim

HOLD = """
import sys, time
from anytraj.benchmark.claims import claim
with claim(sys.argv[1], "seed0-atm-abc", log=lambda m: None, poll=0.05):
    open(sys.argv[2], "w").write(str(time.time()))
    time.sleep(1.5)
    open(sys.argv[2], "a").write(" " + str(time.time()))
"""


def test_a_second_process_waits_until_the_first_releases(tmp_path):
    marker = tmp_path / "held"
    holder = subprocess.Popen([sys.executable, "-c", HOLD, str(tmp_path), str(marker)])
    try:
        while not marker.exists():
            time.sleep(0.02)
        said = []
        with claim(tmp_path, "seed0-atm-abc", log=said.append, poll=0.05):
            took = time.time()
        holder.wait(timeout=30)
    finally:
        holder.kill()
    start, end = map(float, marker.read_text().split())
    assert took >= end > start  # never both at once
    assert len(said) == 1 and f"waiting for pid {holder.pid}," in said[0] and "remove" in said[0]
    assert not list((tmp_path / ".claims").iterdir())  # both released


def test_the_claim_is_released_on_an_error_and_taken_over_from_a_dead_holder(tmp_path):
    with pytest.raises(RuntimeError), claim(tmp_path, "a/b", log=print):
        assert json.loads((tmp_path / ".claims" / "a__b.claim").read_text())["pid"] == os.getpid()
        raise RuntimeError("the stage failed")
    assert not (tmp_path / ".claims" / "a__b.claim").exists()
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    path = tmp_path / ".claims" / "k.claim"
    path.write_text(json.dumps({"host": os.uname().nodename, "pid": int(dead.stdout), "started": "earlier"}))
    said = []
    with claim(tmp_path, "k", log=said.append, poll=0.05):  # a killed run's claim does not block for ever
        pass
    assert not said
    path.write_text('{"host": "x", "pi')  # torn long ago (a write takes an instant)
    old = time.time() - 60
    os.utime(path, (old, old))
    with claim(tmp_path, "k", log=said.append, poll=0.05):
        pass
    assert not said


def test_another_hosts_claim_is_waited_for_and_named(tmp_path):
    path = tmp_path / ".claims" / "k.claim"
    path.parent.mkdir()
    path.write_text(json.dumps({"host": "node-7", "pid": 1, "started": "2026-12-24T10:00:00+00:00"}))
    threading.Timer(0.3, path.unlink).start()  # that run finishes
    said = []
    start = time.time()
    with claim(tmp_path, "k", log=said.append, poll=0.05):
        assert time.time() - start >= 0.3
    assert said == [f"[k] waiting for pid 1 on host node-7, which has been making it since "
                    f"2026-12-24T10:00:00+00:00 (if that run is dead, remove {path})"]  # fmt: skip


@pytest.mark.e2e
def test_two_benchmarks_sharing_a_results_folder_make_each_entry_and_stage_once(tiny_dataset, tiny_tracks, tmp_path):
    """Two `anytraj benchmark` processes started together on one results folder: the track transformer, its
    held-out check and the (method, seed) entry are made by one of them and restored by the other (or not needed
    there); both report the same numbers."""
    results = tmp_path / "results"
    command = [sys.executable, "-m", "anytraj.cli", "benchmark", "--preset", "tiny", "--methods", "atm", "--seeds",
               "1", "--dataset", tiny_dataset, "--set", "labeled_per_task=1", "--results", str(results), "--quiet"]  # fmt: skip
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    runs = [subprocess.Popen([*command, "--out", str(tmp_path / name)], env=env, stdout=subprocess.PIPE,
                             stderr=subprocess.STDOUT, text=True) for name in ("a", "b")]  # fmt: skip
    outputs = [run.communicate(timeout=900)[0] for run in runs]
    assert [run.returncode for run in runs] == [0, 0], outputs

    def records(name: str) -> dict[str, dict]:
        folder = tmp_path / name / "stages"
        return {p.stem.replace("__", "/"): json.loads(p.read_text()) for p in folder.glob("*.json")
                if not p.name.endswith(".pending.json")}  # fmt: skip

    a, b = records("a"), records("b")
    for stage in ("track_transformer", "track_eval", "seed0/atm/train", "seed0/atm/eval"):
        # made by one run; the other restored it, or never needed it (a restored entry needs no policy)
        made = [run for run in (a, b) if stage in run and run[stage].get("source") != "results"]
        assert len(made) == 1, (stage, a.get(stage), b.get(stage))
    assert {a["seed0/atm/eval"].get("source"), b["seed0/atm/eval"].get("source")} == {None, "results"}
    reports = [json.loads((tmp_path / name / "results.json").read_text()) for name in ("a", "b")]
    assert reports[0]["methods"] == reports[1]["methods"] and list(reports[0]["methods"]) == ["atm"]
    assert not list((results / ".claims").iterdir())


@pytest.mark.e2e
def test_the_benchmark_on_ray_makes_the_local_backends_entries(tiny_dataset, tiny_tracks, tmp_path, capsys):
    """The tiny benchmark with its upstream stages and each (method, seed) branch as Ray tasks on a local
    instance (2 CPUs) stores the same evaluations and held-out errors as the local backend, and a rerun restores
    every entry without Ray."""
    from anytraj.benchmark.config import benchmark_config
    from anytraj.benchmark.pipeline import run_benchmark

    def bench(name: str, backend: str) -> dict:
        cfg = benchmark_config("tiny", methods=["atm", "bc"], seeds=1, dataset=tiny_dataset, labeled_per_task=1,
                               results=str(tmp_path / name / "results"), workers=2)  # fmt: skip
        return run_benchmark(cfg, tmp_path / name / "run", progress=False, backend=backend)

    local = bench("local", "local")
    ray = bench("ray", "ray")
    made = capsys.readouterr().out
    # the stage graph as tasks: the track transformer and its held-out evaluation, then the two branches
    for task in ("track_transformer", "track_eval", "seed0/atm", "seed0/bc"):
        assert f"[{task}] made by a Ray task" in made, made
    assert ray["methods"] == local["methods"] and ray["offline_action_mse"] == local["offline_action_mse"]

    def timeless(value):  # wall times differ between any two runs
        if isinstance(value, dict):
            return {k: timeless(v) for k, v in value.items() if k != "seconds"}
        return [timeless(v) for v in value] if isinstance(value, list) else value

    for method in ("atm", "bc"):
        entries = [tmp_path / name / "results" / "entries" / method / "seed0" for name in ("local", "ray")]
        assert (entries[0] / "offline.json").read_bytes() == (entries[1] / "offline.json").read_bytes(), method
        evals = [timeless(json.loads((entry / "eval.json").read_text())) for entry in entries]
        assert evals[0] == evals[1] and evals[0]["episodes"], method  # every episode's steps and success
    again = bench("ray", "ray")  # every entry stored: nothing left for a task, nothing made again
    assert again["methods"] == local["methods"]
    assert all(s["skipped"] for s in again["stages"])
    # --device cuda: each training task asks for a GPU, which this instance lacks: refused by the stage's name
    cfg = benchmark_config("tiny", methods=["atm"], seeds=1, dataset=tiny_dataset, labeled_per_task=1,
                           results=str(tmp_path / "gpu" / "results"), workers=2)  # fmt: skip
    with pytest.raises(ValueError, match=r"track_transformer asks for num_gpus=1, and the Ray cluster has GPU 0"):
        run_benchmark(cfg, tmp_path / "gpu" / "run", progress=False, backend="ray", device="cuda")
