"""`anytraj train-upstream KIND`: one registered upstream stage trained alone, configured as the benchmark
configures it, with the held-out evaluation it declares; bad input fails before anything is written."""

from __future__ import annotations

import json
import shutil

import pytest

from anytraj.benchmark.config import benchmark_config, stage_budget
from anytraj.benchmark.pipeline import plan_benchmark, train_upstream
from anytraj.cli import main
from anytraj.policies.upstream import upstream_stage

TASKS = "reach,button-press-topdown"


@pytest.mark.e2e
def test_a_stage_trains_alone_with_the_benchmarks_config(tiny_dataset, tiny_tracks, tmp_path):
    cfg = benchmark_config("tiny", dataset=tiny_dataset, tasks=TASKS)
    out = tmp_path / "tt"
    assert main(["train-upstream", "track_transformer", tiny_dataset, "--out", str(out), "--preset", "tiny",
                 "--tasks", TASKS, "--quiet"]) == 0  # fmt: skip
    record = json.loads((out / "stage.json").read_text())
    assert (out / "best" / "model.safetensors").exists() or (out / "last" / "model.safetensors").exists()
    # the very config (so the fingerprint's content) a benchmark at this scale trains the stage with
    assert (
        record["config"] == plan_benchmark(cfg, tmp_path / "plan", progress=False).upstream["track_transformer"].config
    )
    assert record["config"] == json.loads(json.dumps(upstream_stage("track_transformer").config(stage_budget(cfg))))
    # the evaluation it declares, on the held-out episodes (every episode here: the tiny dataset holds none out)
    assert record["evaluation"] == "track_eval"
    assert "results" in json.loads((out / "track_eval.json").read_text())


def test_bad_input_fails_before_anything_is_written(tiny_dataset, tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["train-upstream", "track_transformer", str(tmp_path / "none.h5"), "--out", str(out)]) == 2
    assert "none.h5" in capsys.readouterr().err
    bare = tmp_path / "bare.h5"  # a dataset without its tracks sidecar
    shutil.copy(tiny_dataset, bare)
    assert main(["train-upstream", "track_transformer", str(bare), "--out", str(out), "--preset", "tiny"]) == 2
    assert "anytraj annotate" in capsys.readouterr().err
    assert not out.exists()
    out.mkdir()
    (out / "something").write_text("kept")
    cfg = benchmark_config("tiny", dataset=tiny_dataset, tasks=TASKS)
    with pytest.raises(FileExistsError, match="--resume"):
        train_upstream(cfg, "track_transformer", out, progress=False)
    assert (out / "something").read_text() == "kept"
    with pytest.raises(ValueError, match="unknown upstream stage 'nope'"):
        train_upstream(cfg, "nope", tmp_path / "other", progress=False)
    with pytest.raises(SystemExit):  # argparse: KIND is one of the registered stages
        main(["train-upstream", "nope", tiny_dataset, "--out", str(tmp_path / "other")])
