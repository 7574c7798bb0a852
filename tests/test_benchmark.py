"""`anytraj benchmark` end to end at the tiny scale, and the stage cache it stands on."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from anytraj.benchmark.config import BenchmarkConfig, benchmark_config
from anytraj.benchmark.pipeline import methods_for, run_benchmark
from anytraj.benchmark.stages import StageRunner
from anytraj.cli import main
from anytraj.data.format import Dataset
from anytraj.policies import load_policy
from anytraj.policies.ablations import registered_ablations
from anytraj.training.distributed import DistEnv


def quiet(_: str) -> None:
    pass


def test_stage_is_cached_rerun_on_change_and_resumed(tmp_path):
    runner = StageRunner(tmp_path, log=quiet)
    output = tmp_path / "out.txt"
    calls = []

    def write(resume: bool) -> None:
        calls.append(resume)
        output.write_text("done")

    fp1 = runner.run("a", {"x": 1}, [output], write)
    assert runner.run("a", {"x": 1}, [output], write) == fp1 and calls == [False]
    assert runner.records[-1].skipped

    # a downstream stage changes fingerprint with its upstream
    assert runner.run("b", {}, [], lambda r: None, upstream=[fp1]) != runner.run("c", {}, [], lambda r: None)

    stale = []

    def interrupted(resume: bool) -> None:
        stale.append(output.exists())  # a changed config deletes the old output first
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        runner.run("a", {"x": 2}, [output], interrupted)
    assert stale == [False]
    assert not (tmp_path / "stages" / "a.json").exists()  # no record: it did not finish

    output.write_text("partial")
    runner.run("a", {"x": 2}, [output], write)  # same config again: resumed, partial output kept for it
    assert calls == [False, True]
    with pytest.raises(KeyboardInterrupt):
        runner.run("a", {"x": 3}, [output], interrupted)
    runner.run("a", {"x": 4}, [output], write)  # an interrupted run of another config is not resumed
    assert calls == [False, True, False]


def test_config_errors():
    with pytest.raises(ValueError, match="unknown benchmark preset"):
        benchmark_config("huge")
    with pytest.raises(ValueError, match="unknown ablation"):
        benchmark_config("tiny", ablations=["dropout"])
    with pytest.raises(ValueError, match="unknown BenchmarkConfig field"):
        benchmark_config("tiny", epochs=3)
    with pytest.raises(ValueError, match="labeled_per_task"):
        BenchmarkConfig(episodes_per_task=5, labeled_per_task=6)
    names = [m.name for m in methods_for(BenchmarkConfig(ablations=registered_ablations()))]
    assert names[:2] == ["atm", "bc"] and len(names) == len(set(names)) == 11  # videos: atm_own/other_videos


def test_the_benchmark_annotates_with_the_pixel_geometry_unless_told(tmp_path):
    """The committed results' tracks came from the sim tracker's "pixel" geometry: the benchmark keeps it
    (with the fingerprints it had), and the exact "ray" geometry is a new annotation."""
    from anytraj.benchmark.config import benchmark_tracker_params
    from anytraj.benchmark.pipeline import plan_benchmark

    assert benchmark_tracker_params(BenchmarkConfig()) == ({"geometry": "pixel"}, {})
    assert benchmark_tracker_params(BenchmarkConfig(tracker_params={"geometry": "pixel"})) == (
        {"geometry": "pixel"},
        {},
    )
    ray = BenchmarkConfig(tracker_params={"geometry": "ray"})
    assert benchmark_tracker_params(ray) == ({"geometry": "ray"}, {"geometry": "ray"})
    assert benchmark_tracker_params(BenchmarkConfig(tracker="lk")) == ({}, {})
    tiny = benchmark_config("tiny")
    plans = [plan_benchmark(benchmark_config("tiny", tracker_params=p), tmp_path / "run", progress=False)
             for p in ({}, {"geometry": "pixel"}, {"geometry": "ray"})]  # fmt: skip
    assert plans[0].data.fp == plans[1].data.fp != plans[2].data.fp
    assert plans[0].data.config["tracker_params"] == {} and tiny.tracker == "sim"
    with pytest.raises(ValueError, match="geometry must be one of"):
        BenchmarkConfig(tracker_params={"geometry": "mesh"})
    with pytest.raises(ValueError, match="has no parameter"):
        BenchmarkConfig(tracker_params={"radius": 1})


def test_precision_is_part_of_the_protocol(tmp_path):
    """fp32 (the default) keeps the fingerprints made before precision was pinned; bf16 is another protocol:
    every stage that trains or infers, and all that builds on it, fingerprints anew; the data does not."""
    from anytraj.benchmark.pipeline import plan_benchmark

    with pytest.raises(ValueError, match="precision must be one of"):
        BenchmarkConfig(precision="auto")  # "auto" depends on the machine: not a protocol
    fp32, bf16 = (plan_benchmark(benchmark_config("tiny", methods=["atm", "bc", "vpt"], precision=p), tmp_path,
                                 progress=False) for p in ("fp32", "bf16"))  # fmt: skip
    assert benchmark_config("tiny").precision == "fp32"
    assert fp32.data.fp == bf16.data.fp and fp32.protocol != bf16.protocol
    assert "precision" not in fp32.upstream["track_transformer"].config
    for stage in fp32.upstream:
        assert fp32.upstream[stage].fp != bf16.upstream[stage].fp, stage
    for (_, _, *steps32), (_, _, *steps16) in zip(fp32.runs, bf16.runs, strict=True):
        assert all(a.fp != b.fp for a, b in zip(steps32, steps16, strict=True))


def test_pinned_precision_forces_both_and_restores(monkeypatch):
    import os

    from anytraj.training.precision import inference_precision, pinned_precision, resolve_precision

    monkeypatch.setenv("ANYTRAJ_INFERENCE_PRECISION", "bf16")
    monkeypatch.delenv("ANYTRAJ_TRAINING_PRECISION", raising=False)
    with pinned_precision("fp32"):
        assert inference_precision() == "fp32"
        assert resolve_precision("auto", torch.nn.Linear(1, 1), None, torch.device("cpu"), DistEnv()) == "fp32"
        assert resolve_precision("bf16", torch.nn.Linear(1, 1), None, torch.device("cpu"), DistEnv()) == "bf16"
    assert os.environ["ANYTRAJ_INFERENCE_PRECISION"] == "bf16" and "ANYTRAJ_TRAINING_PRECISION" not in os.environ
    with pytest.raises(ValueError, match="precision must be one of"), pinned_precision("auto"):
        pass
    monkeypatch.setenv("ANYTRAJ_TRAINING_PRECISION", "fp16")
    with pytest.raises(ValueError, match="ANYTRAJ_TRAINING_PRECISION must be one of"):
        resolve_precision("auto", torch.nn.Linear(1, 1), None, torch.device("cpu"), DistEnv())


@pytest.mark.e2e
def test_tiny_benchmark_end_to_end(tmp_path, capsys, monkeypatch):
    # forced by hand to bf16 outside: the benchmark's pinned fp32 protocol wins inside, on every CPU kind
    monkeypatch.setenv("ANYTRAJ_INFERENCE_PRECISION", "bf16")
    monkeypatch.setenv("ANYTRAJ_TRAINING_PRECISION", "bf16")
    out = tmp_path / "bench"
    rc = main(["benchmark", "--preset", "tiny", "--out", str(out), "--ablations", "track_length,fusion", "--quiet"])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "report:" in printed and "| mean" in printed.replace("**", "")

    results = json.loads((out / "results.json").read_text())
    assert list(results["methods"]) == ["atm", "bc", "atm_track4", "atm_early", "atm_late"]
    for method in results["methods"].values():
        assert set(method["seeds"]) == {"0", "1"}
        for seed in method["seeds"].values():
            assert set(seed["tasks"]) == {"reach", "button-press-topdown"}
            assert all(t["episodes"] == 1 and 0 <= t["successes"] <= 1 for t in seed["tasks"].values())
    assert results["methods"]["atm"]["seeds"]["0"]["videos"], "seed 0 keeps a rollout video per task"
    assert results["track_prediction"]["all"]["windows"] > 0
    offline = results["offline_action_mse"]
    assert set(offline) == set(results["methods"]) and set(offline["atm"]) == {"0", "1"}
    assert "mse_static_tracks" in offline["atm"]["0"]["errors"]["all"]  # ATM: also with the tracks held still
    assert "mse_static_tracks" not in offline["bc"]["1"]["errors"]["all"]
    assert offline["bc"]["0"]["errors"]["all"]["frames"] > 0
    assert results["config"]["ablations"] == ["track_length", "fusion"]
    html = (out / "report.html").read_text()
    assert "data:image/png;base64," in html and "data:video/mp4;base64," in html
    assert (out / "report.md").read_text().count("|") > 10
    assert (out / "entries" / "atm_late" / "seed1" / "entry.json").exists()  # the run folder is its results folder
    policy = json.loads((out / "policies" / "seed1" / "atm_track4" / "last" / "config.json").read_text())
    assert policy["model_config"]["track_length"] == 4
    assert not json.loads((out / "policies" / "seed0" / "atm_early" / "last" / "config.json").read_text())[
        "model_config"
    ]["late_fusion"]
    assert policy["training"]["precision"] == "fp32"
    track = json.loads((out / "track_transformer" / "last" / "config.json").read_text())
    assert track["training"]["precision"] == "fp32" and results["config"]["precision"] == "fp32"
    entry = json.loads((out / "entries" / "atm" / "seed0" / "entry.json").read_text())
    assert entry["versions"]["inference_precision"] == "fp32"

    # Same command again: every stage is cached and the results are the same.
    cfg = benchmark_config("tiny", ablations=["track_length", "fusion"])
    again = run_benchmark(cfg, out, progress=False)
    assert all(stage["skipped"] for stage in again["stages"])
    assert again["methods"] == results["methods"]

    # A changed policy setting re-runs policies and evaluations only (one seed: the second adds nothing here).
    changed = run_benchmark(benchmark_config("tiny", policy_lr=1e-3, seeds=1), out, progress=False)
    skipped = {s["name"]: s["skipped"] for s in changed["stages"]}
    # cached stages are not even visited upstream of cached ones: collect is cached or untouched
    assert (
        skipped.get("collect", True) and skipped["annotate"] and skipped["track_transformer"] and skipped["track_eval"]
    )
    assert not skipped["seed0/atm/train"] and not skipped["seed0/bc/eval"] and not skipped["seed0/bc/offline"]
    assert list(changed["methods"]) == ["atm", "bc"]


@pytest.mark.e2e
def test_the_converge_budget_selects_on_held_out_data_and_records_where_it_stopped(tmp_path):
    """budget "converge": epochs as a cap, early stopping, the best checkpoint evaluated, the curve and where
    each policy stopped stored with its entry; another protocol than "steps"; no held-out split, refused."""
    from anytraj.benchmark.pipeline import plan_benchmark

    # batches of 32: a few steps per epoch on the tiny data
    cfg = benchmark_config("tiny", budget="converge", episodes_per_task=4, seeds=1, policy_epochs=3,
                           policy_batch_size=32, early_stop_patience=1, tracks_max_steps=None, tracks_epochs=2,
                           tracks_batch_size=32)  # fmt: skip
    steps = plan_benchmark(replace(cfg, budget="steps"), tmp_path / "plan", progress=False)
    out = tmp_path / "bench"
    results = run_benchmark(cfg, out, progress=False)
    assert results["protocol_fingerprint"] != steps.protocol and results["config"]["budget"] == "converge"
    for method in ("atm", "bc"):
        entry = json.loads((out / "entries" / method / "seed0" / "entry.json").read_text())
        training = entry["training"]
        assert 1 <= training["epochs"] <= 3 and training["validations"], training
        assert training["best_valid_loss"] == min(loss for _, loss in training["validations"])
        assert training["stopped_early"] == (training["epochs"] < 3)
        assert entry["train_config"]["budget"]["policy_epochs"] == 3
        assert (out / "entries" / method / "seed0" / "metrics.jsonl").exists()
        offline = json.loads((out / "evals" / "seed0" / f"{method}.offline.json").read_text())
        assert offline["errors"]["all"]["mse"] == pytest.approx(training["best_valid_loss"], rel=1e-6)
        assert results["training"][method]["0"] == training
    report = (out / "report.md").read_text()
    assert "## Training" in report and "![training curves](training.png)" in report
    assert (out / "training.png").read_bytes().startswith(b"\x89PNG")
    track = json.loads((out / "upstream" / "track_transformer" / "entry.json").read_text())
    assert track["config"]["train"]["early_stop_patience"] == 1
    with pytest.raises(ValueError, match="no 'valid' split"):
        plan_benchmark(replace(cfg, episodes_per_task=3), tmp_path / "x", progress=False)


def test_a_given_dataset_is_used_as_it_is_or_annotated(tmp_path, tiny_dataset, tiny_tracks):
    import shutil

    from anytraj.benchmark.data_steps import data_steps
    from anytraj.benchmark.graph import Graph

    cfg = benchmark_config("tiny", dataset=tiny_dataset, tasks="reach,button-press-topdown")
    runner = StageRunner(tmp_path / "run", log=quiet)
    dataset, step, split = data_steps(cfg, tmp_path / "run", cfg.task_list(), progress=False)
    assert str(dataset) == str(Path(tiny_dataset).resolve()) and split in ("valid", "all")
    Graph(runner).ensure(step)
    # collected by anytraj: the same stage (and fingerprint) as the benchmark's own collection; its tracks
    # were made with other sampling than the benchmark's, so they are taken as they are
    assert [r.name for r in runner.records] == ["collect", "tracks"]
    with Dataset(tiny_dataset) as ds:
        assert step.upstream[0].config == json.loads(json.dumps(ds.env_args["collect"]))
    assert data_steps(cfg, tmp_path / "run", cfg.task_list(), progress=False)[1].fp == step.fp

    bare = tmp_path / "bare.h5"
    shutil.copy(tiny_dataset, bare)  # no sidecar: the benchmark annotates it
    cfg = benchmark_config("tiny", dataset=str(bare))
    runner = StageRunner(tmp_path / "run2", log=quiet)
    _, annotated, _ = data_steps(cfg, tmp_path / "run2", cfg.task_list(), progress=False)
    Graph(runner).ensure(annotated)
    assert [r.name for r in runner.records] == ["collect", "annotate"]
    assert (tmp_path / "bare.tracks.h5").exists() and annotated.upstream[0].fp == step.upstream[0].fp
    # the sidecar the benchmark made is recognized as its own on another machine (a fresh run folder)
    _, again, _ = data_steps(cfg, tmp_path / "run3", cfg.task_list(), progress=False)
    assert again.name == "annotate" and again.fp == annotated.fp
    with pytest.raises(FileNotFoundError, match="does not exist"):
        data_steps(benchmark_config("tiny", dataset=str(tmp_path / "nope.h5")), tmp_path, [], False)
    # the dataset changed since its tracks were made: refused at planning, naming the sidecar
    import h5py

    with h5py.File(bare, "r+") as f:
        env_args = json.loads(f["data"].attrs["env_args"])
        f["data"].attrs["env_args"] = json.dumps({**env_args, "note": "edited"})
    with pytest.raises(ValueError, match=r"bare\.tracks\.h5.*made for another dataset"):
        data_steps(cfg, tmp_path / "run4", cfg.task_list(), progress=False)
    assert not (tmp_path / "run4").exists()


@pytest.mark.e2e
def test_results_accumulate_across_machines(tmp_path):
    """A results folder extended run by run, each from a fresh run folder (a new machine): finished
    (method, seed) entries are reused, the track transformer is restored instead of retrained, and the
    report holds every entry made under the same protocol."""
    store = tmp_path / "results"
    # b, c and d take a's collected and annotated dataset (--dataset) instead of making it again: a dataset
    # collected by anytraj has the benchmark's own data fingerprints (test_a_given_dataset_is_used_as_it_is_or_annotated)
    collected = tmp_path / "a" / "data" / "tasks.h5"

    def bench(name: str, **overrides):
        given = {"dataset": str(collected)} if collected.exists() else {}
        cfg = benchmark_config("tiny", results=str(store), **given, **overrides)
        out = run_benchmark(cfg, tmp_path / name, progress=False)
        return out, {s["name"]: s for s in out["stages"]}

    first, _ = bench("a", methods=["bc"], seeds=1)
    assert list(first["methods"]) == ["bc"] and (store / "entries" / "bc" / "seed0" / "policy").is_dir()

    second, stages = bench("b", methods=["atm"], seeds=1)
    assert list(second["methods"]) == ["atm", "bc"]  # bc joins from the results folder: same protocol
    assert second["methods"]["bc"] == first["methods"]["bc"]
    assert not stages["track_transformer"]["skipped"] and (store / "upstream" / "track_transformer").is_dir()
    stored = load_policy(store / "entries" / "atm" / "seed0" / "policy")  # with its track transformer beside it
    assert stored.policy_type == "atm" and stored.track_model is not None

    third, stages = bench("c", methods=["atm", "bc"], seeds=2)
    assert stages["seed0/atm/eval"]["source"] == "results" and stages["seed0/bc/offline"]["source"] == "results"
    assert "seed0/atm/train" not in stages  # nothing it would only have needed for a stored entry ran
    assert stages["track_transformer"]["source"] == "results"  # restored, not retrained, for seed 1
    assert not stages["seed1/atm/train"]["skipped"] and not stages["seed1/bc/eval"]["skipped"]
    assert {m: set(e["seeds"]) for m, e in third["methods"].items()} == {"atm": {"0", "1"}, "bc": {"0", "1"}}
    assert third["methods"]["atm"]["seeds"]["0"] == second["methods"]["atm"]["seeds"]["0"]
    report = json.loads((store / "results.json").read_text())
    assert report["methods"] == third["methods"] and (store / "report.html").exists()
    assert (tmp_path / "c" / "report.html").exists()

    # another protocol (a different training budget): its entries replace these, the others are left out
    changed, _ = bench("d", methods=["bc"], seeds=1, policy_lr=1e-3)
    assert list(changed["methods"]) == ["bc"] and "atm seed 0" in changed["notes"][0]


def test_the_committed_mw10_results_are_current_and_extendable(tmp_path):
    """docs/results/mw10 holds, for every (method, seed) of its recorded configuration, the entry with the
    fingerprint today's code computes, and the track transformer to restore: a new machine extends the
    comparison from the committed folder alone (it regenerates only the deterministic dataset)."""
    from anytraj.benchmark.pipeline import plan_benchmark
    from anytraj.benchmark.report import write_report
    from anytraj.benchmark.store import ResultsStore
    from anytraj.config_io import dataclass_from_dict

    root = Path(__file__).resolve().parents[1] / "docs" / "results" / "mw10"
    recorded = json.loads((root / "results.json").read_text())
    store = ResultsStore(root)
    # every method with a stored entry, not only the last run's (--methods names the ones it adds)
    methods = list(dict.fromkeys([*recorded["config"]["methods"], *(e["dir"].parent.name for e in store.entries())]))
    cfg = dataclass_from_dict(
        BenchmarkConfig, {**recorded["config"], "methods": methods, "results": str(root)}, check_types=False
    )
    plan = plan_benchmark(cfg, tmp_path / "run", store, progress=False)
    runs = [(m.name, s) for m, s, *_ in plan.runs]
    assert {("atm", 0), ("bc", 0), ("atm", 1), ("bc", 1)} <= set(runs)
    current = 0
    for method, seed, _, evaluation, offline in plan.runs:
        entry = store.matching(method.name, seed, evaluation.fp)
        if method.name in ("atm", "bc"):  # the comparison every later method joins
            assert entry is not None, (method.name, seed)
        if entry is not None:
            assert entry["offline_fingerprint"] == offline.fp, (method.name, seed)
            current += 1
    assert current == len(store.entries())  # no stored entry is stale (a method still running has none yet)
    assert store.upstream("track_transformer", plan.upstream["track_transformer"].fp) is not None
    assert store.upstream("track_eval", plan.evaluations["track_eval"].fp) is not None
    for kind, step in plan.upstream.items():  # every other stored pre-training stage is today's too
        if store.upstream_dir(kind).exists():
            assert store.upstream(kind, step.fp) is not None, kind
    # ... and a new method's entries would join this report: they share its protocol
    assert all(e["protocol_fingerprint"] == plan.protocol for e in store.entries())
    # the results written before entries existed still render with today's report code
    write_report(json.loads((root / "results_legacy.json").read_text()), tmp_path / "legacy")
    assert "| door-open | 100 ± 0 % | 0 ± 0 % |" in (tmp_path / "legacy" / "report.md").read_text()
