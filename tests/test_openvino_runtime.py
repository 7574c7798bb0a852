"""The opt-in OpenVINO runtime (ANYTRAJ_INFERENCE_RUNTIME=openvino): the track transformer's tracks and an ATM
policy's actions as torch computes them, in fp32 to float rounding and in bf16 about as closely as torch's own
bf16; exported again after a weight changes and not otherwise; used only when asked for."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from anytraj import load_policy
from anytraj.envs import make
from anytraj.models.configuration_track_transformer import TrackTransformerConfig
from anytraj.models.modeling_track_transformer import TrackTransformer
from anytraj.policies.atm.track_cache import predict_grid_tracks
from anytraj.training.bf16_inference import inference_autocast
from anytraj.training.openvino_runtime import RUNTIME_ENV, exports, inference_runtime, openvino_function

pytest.importorskip("openvino")

# These cases run in a process of their own (test_the_cases_in_their_own_process, below), so that a crash of
# OpenVINO's native code fails one test instead of ending the suite: in stop 43 a later test that trained with a
# DataLoader worker segfaulted after them in the same process. Its trigger, found since: the compiled models
# and the Cores that made them were dropped, then the process forked (the worker); one Core kept for the
# process's life (`openvino_runtime.openvino_core`) ends it, and the last case below guards it.
INNER = "ANYTRAJ_OPENVINO_TESTS_INNER"
inner_only = pytest.mark.skipif(os.environ.get(INNER) != "1", reason="run by test_the_cases_in_their_own_process")

TINY = dict(image_size=32, patch_size=8, num_points=4, horizon=8, track_patch_size=4, dim=32, depth=2, heads=2,
            text_dim=16)  # fmt: skip


def _model() -> TrackTransformer:
    torch.manual_seed(0)
    model = TrackTransformer(TrackTransformerConfig(**TINY)).eval()
    torch.nn.init.normal_(model.track_head.weight, std=0.3)  # zero at init: every track would be its query point
    return model


def _inputs(B: int = 3) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(1)
    return torch.rand(B, 3, 32, 32, generator=g), torch.randn(B, 16, generator=g), torch.rand(B, 4, 2, generator=g)


@inner_only
def test_openvino_gives_torchs_tracks_and_follows_changed_weights():
    model, inputs = _model(), _inputs()
    exact = model.predict(*inputs)
    assert not torch.allclose(exact[:, :, 1:], inputs[2][:, :, None].expand_as(exact[:, :, 1:]))
    predict = {p: openvino_function(model, "predict", model.predict, p) for p in ("fp32", "bf16")}
    torch.testing.assert_close(predict["fp32"](*inputs), exact, atol=1e-5, rtol=1e-5)
    with inference_autocast("bf16", model):
        torch_bf16 = model.predict(*inputs).float()
    bf16 = predict["bf16"](*inputs)
    assert (bf16 - exact).abs().mean() <= 3 * (torch_bf16 - exact).abs().mean() + 1e-4
    made = exports()
    for _ in range(3):  # alternating functions and precisions reuse their exports
        predict["fp32"](*inputs), predict["bf16"](*inputs)
    assert exports() == made and exports(model) == 2
    with torch.no_grad():  # what an optimizer step or a load does: the export must not be reused
        model.track_head.weight.mul_(-1.0)
    torch.testing.assert_close(predict["fp32"](*inputs), model.predict(*inputs), atol=1e-5, rtol=1e-5)
    assert exports() == made + 1 and exports(model) == 1  # the stale ones dropped
    with pytest.raises(ValueError, match="precision must be one of"):
        openvino_function(model, "predict", model.predict, "fp16")


@inner_only
def test_predict_grid_tracks_runs_openvino_only_when_asked(monkeypatch):
    model = _model()
    frames = (np.random.default_rng(0).random((5, 32, 32, 3)) * 255).astype(np.uint8)
    text = np.random.default_rng(1).standard_normal(16).astype(np.float32)
    monkeypatch.delenv(RUNTIME_ENV, raising=False)
    reference = predict_grid_tracks(model, frames, text, num_points=4, batch_size=2, precision="fp32")
    assert inference_runtime() == "torch" and exports(model) == 0
    monkeypatch.setenv(RUNTIME_ENV, "openvino")
    tracks = predict_grid_tracks(model, frames, text, num_points=4, batch_size=2, precision="fp32")
    assert exports(model) == 2  # once per batch shape (2, then the last frame's 1), then reused
    np.testing.assert_allclose(tracks, reference, atol=1e-5)
    monkeypatch.setenv(RUNTIME_ENV, "onnx")
    with pytest.raises(ValueError, match="ANYTRAJ_INFERENCE_RUNTIME must be one of"):
        predict_grid_tracks(model, frames, text, num_points=4)


@inner_only
@pytest.mark.parametrize("kind", ["atm", "bc"])
def test_a_policy_acts_on_openvino_as_on_torch(tiny_policies, monkeypatch, kind):
    """A whole episode (its window filling up, BC's text token) in fp32: the same actions to float rounding."""

    def episode() -> np.ndarray:
        policy = load_policy(tiny_policies[kind])
        policy.precision = "fp32"
        env = make("metaworld", "reach", image_size=64)
        policy.reset(env.instruction)
        obs, _ = env.reset(seed=4)
        actions = []
        for _ in range(5):
            actions.append(policy.select_action(obs))
            obs, *_ = env.step(actions[-1])
        env.close()
        return np.stack(actions)

    monkeypatch.delenv(RUNTIME_ENV, raising=False)
    reference = episode()
    monkeypatch.setenv(RUNTIME_ENV, "openvino")
    before = exports()
    np.testing.assert_allclose(episode(), reference, atol=1e-4)
    assert exports() > before  # it did run on OpenVINO


@inner_only
def test_a_dataloader_worker_forks_safely_after_openvino_models_are_dropped(tmp_path, monkeypatch):
    """Compiled models dropped (their module collected), then training whose DataLoader forks a worker: this
    segfaulted the parent while each compile made and dropped its own OpenVINO Core."""
    import gc

    from anytraj.training import train
    from test_training import ToyDataset, base_config, fresh_model

    model, inputs = _model(), _inputs()
    for precision in ("fp32", "bf16"):
        openvino_function(model, "predict", model.predict, precision)(*inputs)
    del model
    gc.collect()
    monkeypatch.setenv("ANYTRAJ_PREFETCH", "2")
    result = train(
        fresh_model(), ToyDataset(64), ToyDataset(24, seed=1), base_config(tmp_path, epochs=2, num_workers=1)
    )
    assert result.step > 0


@pytest.mark.skipif(os.environ.get(INNER) == "1", reason="the outer run")
def test_the_cases_in_their_own_process():
    out = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", __file__],
                         env={**os.environ, INNER: "1"}, capture_output=True, text=True, timeout=1200)  # fmt: skip
    assert out.returncode == 0, out.stdout[-4000:] + out.stderr[-2000:]
    assert "5 passed" in out.stdout, out.stdout[-2000:]
