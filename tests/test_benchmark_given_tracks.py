"""A benchmark given a trained track transformer (`tracks_checkpoint`, what `make demo` uses)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from anytraj.benchmark.config import benchmark_config
from anytraj.benchmark.pipeline import plan_benchmark, run_benchmark
from anytraj.models.training_track_transformer import train_track_transformer
from anytraj.training.config import TrainConfig

pytestmark = pytest.mark.e2e  # end to end: `make test-fast` leaves these out


@pytest.fixture(scope="module")
def tiny_tt(tiny_dataset, tiny_tracks, tmp_path_factory):
    out = tmp_path_factory.mktemp("given_tt")
    cfg = TrainConfig(out_dir=str(out), max_steps=2, batch_size=4, lr=1e-3, warmup_steps=0, precision="fp32",
                      progress=False, tensorboard=False)  # fmt: skip
    return train_track_transformer(tiny_dataset, cfg, model_overrides={"dim": 32, "depth": 1, "heads": 2}).last_path


def test_a_given_track_transformer_is_used_instead_of_trained(tmp_path, tiny_tt):
    out = tmp_path / "run"
    stale = out / "upstream" / "track_eval" / "track_eval.json"  # another track transformer's evaluation
    stale.parent.mkdir(parents=True)
    stale.write_text(json.dumps({"results": {"all": {"ade_px": 1.0}}}))
    cfg = benchmark_config("tiny", tracks_checkpoint=str(tiny_tt), image_size=64, seeds=1)
    results = run_benchmark(cfg, out, progress=False)
    stages = {p.stem for p in (out / "stages").glob("*.json")}
    assert "track_transformer" in stages and "annotate" not in stages and "track_eval" not in stages
    assert not (out / "track_transformer" / "last").exists()  # not trained: copied
    copied = out / "policies" / "seed0" / "atm" / "track_transformer" / "model.safetensors"
    assert copied.read_bytes() == (tiny_tt / "model.safetensors").read_bytes()
    assert set(results["methods"]) == {"atm", "bc"} and results["track_prediction"] is None
    assert "was not trained in this run" in (out / "report.md").read_text()

    # the fingerprint is the weights', not the path's: a copy elsewhere is the same stage
    moved = tmp_path / "elsewhere"
    shutil.copytree(tiny_tt, moved)
    same = plan_benchmark(benchmark_config("tiny", tracks_checkpoint=str(moved), image_size=64), out)
    first = plan_benchmark(cfg, out)
    assert same.upstream["track_transformer"].fp == first.upstream["track_transformer"].fp


def test_a_bad_track_checkpoint_fails_before_any_output(tmp_path, tiny_dataset):
    out = tmp_path / "run"
    with pytest.raises(FileNotFoundError, match=r"tracks_checkpoint .*nope.*tracks_checkpoint=null"):
        run_benchmark(benchmark_config("tiny", tracks_checkpoint=str(tmp_path / "nope")), out, progress=False)
    assert not out.exists()
    wrong = tmp_path / "wrong"
    wrong.mkdir()
    (wrong / "config.json").write_text(json.dumps({"model_type": "track_policy", "model_config": {}}))
    (wrong / "model.safetensors").write_bytes(b"")
    with pytest.raises(ValueError, match="'track_policy' model, expected a track_transformer"):
        run_benchmark(benchmark_config("tiny", tracks_checkpoint=str(wrong)), out, progress=False)
    assert not out.exists()


def test_the_demo_preset_points_at_the_committed_track_transformer(monkeypatch, tmp_path):
    monkeypatch.chdir(Path(__file__).resolve().parents[1])  # `make demo` runs from the repository root
    cfg = benchmark_config("demo")
    plan = plan_benchmark(cfg, tmp_path / "demo")  # planning reads the checkpoint, writes nothing
    assert not (tmp_path / "demo").exists()
    assert plan.upstream["track_transformer"].config == {"given": plan.upstream["track_transformer"].config["given"]}
    assert cfg.task_list() == ["door-open", "window-open", "window-close", "drawer-close"]


def test_a_method_fingerprints_alike_whatever_runs_beside_it(tmp_path):
    """BC alone, BC beside ATM, BC beside policies with other upstream stages: the same stages, so
    one results folder matches its entry in every comparison."""

    def bc_train(methods: list[str]) -> str:
        plan = plan_benchmark(benchmark_config("tiny", methods=methods), tmp_path)
        return next(train.fp for method, _, train, _, _ in plan.runs if method.name == "bc")

    assert bc_train(["bc"]) == bc_train(["atm", "bc"]) == bc_train(["vpt", "bc"])
