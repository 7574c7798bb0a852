"""Track transformer end to end on the tiny annotated dataset: train, resume, evaluate, visualize."""

from __future__ import annotations

import json

import imageio.v3 as iio
import numpy as np
import pytest
import torch

from anytraj.cli import main
from anytraj.data.format import Dataset
from anytraj.models.evaluation_track_transformer import displacement_errors, evaluate_track_model
from anytraj.models.training_track_transformer import load_track_transformer, train_track_transformer
from anytraj.text.encoder import embed_instructions
from anytraj.training.checkpoint import CheckpointError
from anytraj.training.config import TrainConfig

TINY_MODEL = {"dim": 32, "depth": 1, "heads": 2, "dropout": 0.1}


def _train(dataset: str, out, max_steps: int, resume: bool = False, on_step=None):
    cfg = TrainConfig(out_dir=str(out), max_steps=max_steps, batch_size=8, lr=1e-3, warmup_steps=2, precision="fp32",
                      log_every=2, save_every_steps=3, progress=False, tensorboard=False)  # fmt: skip
    return train_track_transformer(
        dataset, cfg, preset="small", model_overrides=TINY_MODEL, resume=resume, on_step=on_step
    )


@pytest.fixture(scope="module")
def trained(tiny_dataset, tiny_tracks, tmp_path_factory):
    out = tmp_path_factory.mktemp("tt")
    return _train(tiny_dataset, out, max_steps=8), out


def test_training_writes_self_describing_checkpoints(trained, tiny_dataset):
    result, _out = trained
    _model, meta = load_track_transformer(result.last_path)
    assert meta["model_type"] == "track_transformer" and meta["dataset"]["views"] == ["agentview", "eye_in_hand"]
    assert meta["model_config"]["dim"] == 32 and meta["text_encoder"]["pooling"] == "mean"
    assert sorted(p.name for p in result.last_path.iterdir()) == ["config.json", "model.safetensors"]
    json.loads((result.last_path / "config.json").read_text())  # plain JSON, nothing to unpickle


def test_resume_after_interruption_is_bit_identical(tiny_dataset, tiny_tracks, trained, tmp_path):
    result, _ = trained

    def interrupt(step: int, _metrics: dict) -> None:
        if step == 5:
            raise KeyboardInterrupt  # as Ctrl-C would, between two steps

    with pytest.raises(KeyboardInterrupt):
        _train(tiny_dataset, tmp_path, max_steps=8, on_step=interrupt)
    resumed = _train(tiny_dataset, tmp_path, max_steps=8, resume=True)
    a, _ = load_track_transformer(result.last_path)
    b, _ = load_track_transformer(resumed.last_path)
    for (name, x), (_, y) in zip(a.state_dict().items(), b.state_dict().items(), strict=True):
        assert torch.equal(x, y), name


def test_eval_reports_errors_against_staying_still(trained, tiny_dataset):
    result, _ = trained
    model, _meta = load_track_transformer(result.last_path)
    with Dataset(tiny_dataset) as ds:
        demos = ds.demo_names[:2]
        instructions = sorted({str(ds.attrs(d)["instruction"]) for d in demos})
    embeddings = embed_instructions(instructions)
    results = evaluate_track_model(model, tiny_dataset, demos, embeddings, ["agentview"], stride=8, progress=False)
    assert "all" in results and results["all"]["windows"] > 0
    assert results["all"]["stay_ade_px"] > 0 and np.isfinite(results["all"]["ade_px"])


def test_displacement_errors_count_visible_future_steps_only():
    true = np.zeros((1, 1, 4, 2))
    pred = true.copy()
    pred[0, 0, :, 0] = 0.5  # half an image to the right at every step
    vis = np.array([[[True, True, False, True]]])
    ade, fde, n_ade, n_fde = displacement_errors(pred, true, vis, (10, 20))
    assert (n_ade, n_fde) == (2, 1) and ade == pytest.approx(20.0) and fde == pytest.approx(10.0)


def test_cli_eval_and_prediction_video(trained, tiny_dataset, tmp_path, capsys):
    result, _ = trained
    assert main(["eval-tracks", str(result.last_path), tiny_dataset, "--split", "all", "--stride", "16",
                 "--json", str(tmp_path / "e.json"), "--markdown", str(tmp_path / "e.md")]) == 0  # fmt: skip
    assert "stay ADE" in capsys.readouterr().out
    assert json.loads((tmp_path / "e.json").read_text())["results"]["all"]["windows"] > 0
    assert "stay ADE" in (tmp_path / "e.md").read_text() and "all (agentview)" in (tmp_path / "e.md").read_text()
    video = tmp_path / "predict.mp4"
    assert main(["viz", "predict", str(result.last_path), tiny_dataset, "--episode", "0", "--out", str(video)]) == 0
    with Dataset(tiny_dataset) as ds:
        assert iio.imread(video).shape[0] == ds.length("demo_0")


def test_loading_the_wrong_model_type_is_a_clear_error(trained, tmp_path):
    from anytraj.training.checkpoint import load_checkpoint

    result, _ = trained
    with pytest.raises(CheckpointError, match="policy"):
        load_checkpoint(result.last_path, expected_type="track_policy")
    broken = tmp_path / "broken"
    broken.mkdir()
    meta = json.loads((result.last_path / "config.json").read_text())
    meta["model_config"]["colour"] = 3
    (broken / "config.json").write_text(json.dumps(meta))
    (broken / "model.safetensors").write_bytes((result.last_path / "model.safetensors").read_bytes())
    with pytest.raises((CheckpointError, ValueError), match="colour"):
        load_track_transformer(broken)
