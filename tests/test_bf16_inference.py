"""bf16 inference's fast path (training/bf16_inference.py): the same function as SDPA and plain autocast, the fp32
weights untouched, the cached casts made again when a weight changes."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F  # noqa: N812 (the PyTorch idiom)
from torch import nn

from anytraj.models.configuration_track_transformer import config_from_preset
from anytraj.models.modeling_track_transformer import TrackTransformer
from anytraj.training.bf16_inference import FAST_PATH_ENV, attention, bf16_weights, inference_autocast


def _qkv(seed: int, shape=(2, 4, 37, 16), dtype=torch.bfloat16):
    g = torch.Generator().manual_seed(seed)
    return [torch.randn(shape, generator=g).to(dtype) for _ in range(3)]


@pytest.mark.parametrize("masked", [False, True])
def test_bf16_attention_matches_fp32_sdpa_within_bf16_rounding(masked):
    q, k, v = _qkv(0)
    mask = None
    if masked:  # a causal-style boolean mask, True = attend (every row keeps at least its diagonal)
        mask = torch.ones(37, 37, dtype=torch.bool).tril()
    exact = F.scaled_dot_product_attention(q.float(), k.float(), v.float(), attn_mask=mask)
    fused_bf16 = F.scaled_dot_product_attention(q, k, v, attn_mask=mask).float()
    ours = attention(q, k, v, mask)
    assert ours.dtype == torch.bfloat16
    ours_err = (ours.float() - exact).abs().max().item()
    fused_err = (fused_bf16 - exact).abs().max().item()
    assert ours_err < 3e-2
    assert ours_err <= 2 * fused_err + 1e-3  # no worse than torch's own bf16 kernel, up to rounding luck


def test_attention_takes_sdpa_for_fp32_exactly():
    q, k, v = _qkv(1, dtype=torch.float32)
    assert torch.equal(attention(q, k, v), F.scaled_dot_product_attention(q, k, v))


def test_broken_attention_is_caught():
    """The comparison above can fail: attention with the softmax over the wrong axis is far off."""
    q, k, v = _qkv(2)
    exact = F.scaled_dot_product_attention(q.float(), k.float(), v.float())
    wrong = ((q.float() @ k.float().transpose(-1, -2)) * q.shape[-1] ** -0.5).softmax(dim=-2) @ v.float()
    assert (wrong - exact).abs().max().item() > 3e-2


def test_bf16_weights_casts_once_restores_fp32_and_follows_changes():
    torch.manual_seed(0)
    net = nn.Sequential(nn.Linear(8, 16), nn.LayerNorm(16), nn.Linear(16, 4))
    weight = net[0].weight
    x = torch.randn(3, 8)
    with torch.no_grad(), bf16_weights(net):
        assert net[0].weight.dtype == torch.bfloat16 and net[2].bias.dtype == torch.bfloat16
        assert net[1].weight.dtype == torch.float32  # norms stay fp32
        first = net[0].weight
    assert net[0].weight is weight and weight.dtype == torch.float32  # the fp32 parameter is back
    with torch.no_grad(), bf16_weights(net):
        assert net[0].weight is first  # cached, not cast again
    with torch.no_grad():
        weight.add_(1.0)  # what an optimizer step or a load does
    with torch.no_grad(), bf16_weights(net):
        assert net[0].weight is not first
        assert torch.allclose(net[0].weight.float(), weight, atol=1e-2, rtol=1e-2)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            y = net(x)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        assert torch.equal(y, net(x))  # the same bf16 function as plain autocast (same casts, made earlier)


def test_bf16_weights_restores_after_an_error_and_handles_a_module_twice():
    net = nn.Linear(4, 4)
    weight = net.weight
    with pytest.raises(RuntimeError, match="boom"), bf16_weights(net, net):
        raise RuntimeError("boom")
    assert net.weight is weight


def test_inference_tensors_are_cast_every_time():
    with torch.inference_mode():
        net = nn.Linear(4, 4)
        with bf16_weights(net):
            assert net.weight.dtype == torch.bfloat16
        net.weight.add_(1.0)  # invisible to a version counter: the cast must not be a stale cache
        with bf16_weights(net):
            assert torch.allclose(net.weight.float(), net._parameters["weight"].float())
    assert net.weight.dtype == torch.float32


@pytest.mark.parametrize("fast", ["1", "0"])
def test_track_transformer_bf16_paths_stay_close_to_fp32(monkeypatch, fast):
    """The small track transformer with trained-like (non-zero) heads: the fast bf16 path deviates from fp32 no
    more than plain autocast does (both bf16 rounding), and switching the fast path off gives plain autocast."""
    torch.manual_seed(0)
    model = TrackTransformer(config_from_preset("small")).eval()
    nn.init.normal_(model.track_head.weight, std=0.05)  # zero at init: every prediction would be the query point
    c = model.config
    image, text, query = torch.rand(2, 3, c.image_size, c.image_size), torch.randn(2, c.text_dim), torch.rand(2, 32, 2)
    exact = model.predict(image, text, query)
    monkeypatch.setenv(FAST_PATH_ENV, "0")
    with torch.autocast("cpu", dtype=torch.bfloat16):
        plain = model.predict(image, text, query)
    monkeypatch.setenv(FAST_PATH_ENV, fast)
    with inference_autocast("bf16", model):
        ours = model.predict(image, text, query)
    plain_err, ours_err = (plain - exact).abs().mean().item(), (ours - exact).abs().mean().item()
    assert 0 < plain_err < 1e-2
    if fast == "0":
        assert torch.equal(ours, plain)
    else:
        assert ours_err < 1.5 * plain_err
    with inference_autocast("fp32", model):
        assert torch.equal(model.predict(image, text, query), exact)


def test_compiled_track_transformer_predicts_as_eager(monkeypatch):
    """ANYTRAJ_COMPILE_INFERENCE=1: predict_grid_tracks through torch.compile gives the eager tracks (fp32: up to
    reduction order), and off it is the model's own method."""
    import numpy as np

    from anytraj.policies.atm.track_cache import predict_grid_tracks
    from anytraj.training.bf16_inference import COMPILE_ENV, compiled

    torch.manual_seed(0)
    model = TrackTransformer(config_from_preset("small")).eval()
    nn.init.normal_(model.track_head.weight, std=0.05)
    frames = np.random.default_rng(0).integers(0, 256, (2, 128, 128, 3), dtype=np.uint8)
    text = np.random.default_rng(1).standard_normal(model.config.text_dim).astype(np.float32)
    monkeypatch.setenv(COMPILE_ENV, "0")
    assert compiled(model, "predict") == model.predict
    eager = predict_grid_tracks(model, frames, text, precision="fp32")
    monkeypatch.setenv(COMPILE_ENV, "1")
    ours = predict_grid_tracks(model, frames, text, precision="fp32")
    assert np.abs(ours - eager).max() < 1e-5
    assert np.abs(eager - eager[:, :, :1]).max() > 1e-3  # the tracks move: the comparison can fail
