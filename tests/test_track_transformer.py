"""Track transformer: invariances, masking, overfitting a tiny batch, config, presets, bf16."""

from __future__ import annotations

import pytest
import torch

from anytraj.models.configuration_track_transformer import PRESETS, TrackTransformerConfig, config_from_preset
from anytraj.models.modeling_track_transformer import TrackTransformer, patchify, unpatchify

TINY = dict(
    image_size=32, patch_size=8, num_points=4, horizon=8, track_patch_size=4, dim=32, depth=2, heads=2, text_dim=16
)


def tiny(**overrides) -> TrackTransformer:
    torch.manual_seed(0)
    return TrackTransformer(TrackTransformerConfig(**{**TINY, **overrides}))


def make_batch(cfg: TrackTransformerConfig, B: int = 3, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    K, H = cfg.num_points, cfg.horizon
    query = torch.rand(B, K, 1, 2, generator=g) * 0.6 + 0.2  # (B, K, 1, 2)
    velocity = (torch.rand(B, K, 1, 2, generator=g) - 0.5) * 0.04  # (B, K, 1, 2) per step
    steps = torch.arange(H, dtype=torch.float32).view(1, 1, H, 1)
    coarse = torch.rand(B, cfg.in_channels, 4, 4, generator=g)  # smooth images: masked patches are inferable
    image = torch.nn.functional.interpolate(coarse, size=cfg.image_size, mode="bilinear", align_corners=False)
    return {
        "image": image,
        "text_emb": torch.randn(B, cfg.text_dim, generator=g),
        "tracks": query + velocity * steps,  # (B, K, H, 2)
        "vis": torch.rand(B, K, H, generator=g) > 0.2,
    }


def test_permuting_query_points_permutes_predictions():
    model = tiny().eval()
    b = make_batch(model.config)
    # offsets are zero at init (the head starts at "points stay"); give it weights so the test bites
    torch.nn.init.normal_(model.track_head.weight, std=0.5)
    query = b["tracks"][:, :, 0]  # (B, K, 2)
    perm = torch.tensor([2, 0, 3, 1])
    out = model.predict(b["image"], b["text_emb"], query)
    out_perm = model.predict(b["image"], b["text_emb"], query[:, perm])
    assert out.shape == (3, 4, 8, 2)
    torch.testing.assert_close(out_perm, out[:, perm], atol=1e-5, rtol=1e-5)
    assert not torch.allclose(out[:, :, 1:], query.unsqueeze(2).expand_as(out[:, :, 1:]))  # not trivially static
    # any number of points works (no per-point parameters)
    assert model.predict(b["image"], b["text_emb"], query[:, :2]).shape == (3, 2, 8, 2)


def test_inference_computes_only_the_track_tokens_of_the_last_block_with_the_same_tracks():
    """predict skips the image head and the last block's image and text outputs (nobody reads them): its
    tracks are the full forward pass's, to float rounding (fp32 here, pinned)."""
    model = tiny(depth=3).eval()
    for p in model.parameters():  # every weight non-trivial, the zero-initialized head included
        torch.nn.init.normal_(p, std=0.2)
    b = make_batch(model.config)
    query = b["tracks"][:, :, 0]
    mask = model.image_mask(3, mask_images=False)
    full, patches = model._predict(model.normalize_image(b["image"]), b["text_emb"], query, mask)
    assert patches is not None and patches.shape == (3, model.config.num_patches, 8 * 8 * 3)
    fast = model.predict(b["image"], b["text_emb"], query)
    torch.testing.assert_close(fast, full, atol=1e-5, rtol=1e-5)
    assert not torch.allclose(fast[:, :, 1:], query.unsqueeze(2).expand_as(fast[:, :, 1:]))
    torch.testing.assert_close(model.predict_tracks(b, mask_images=False), full, atol=1e-5, rtol=1e-5)


def test_hidden_future_positions_do_not_leak():
    model = tiny(mask_ratio=0.5)
    torch.nn.init.normal_(model.track_head.weight, std=0.5)
    b = make_batch(model.config)
    changed = dict(b, tracks=b["tracks"].clone())
    changed["tracks"][:, :, 1:] += torch.randn_like(changed["tracks"][:, :, 1:])
    model.eval()
    torch.testing.assert_close(model.predict_tracks(b), model.predict_tracks(changed), atol=0, rtol=0)
    model.train()  # also with masking + dropout on, same random draws
    torch.manual_seed(1)
    a = model.predict_tracks(b, generator=torch.Generator().manual_seed(5))
    torch.manual_seed(1)
    c = model.predict_tracks(changed, generator=torch.Generator().manual_seed(5))
    torch.testing.assert_close(a, c, atol=0, rtol=0)
    # ... while the loss does see the targets
    assert model.eval()(b)[0].item() != model(changed)[0].item()


@pytest.mark.parametrize("ratio", [0.0, 0.3, 0.5, 0.75])
def test_mask_ratio_respected(ratio):
    model = tiny(mask_ratio=ratio)
    P = model.config.num_patches
    model.train()
    mask = model.image_mask(5, generator=torch.Generator().manual_seed(0))
    assert mask.shape == (5, P)
    assert mask.sum(1).tolist() == [round(ratio * P)] * 5
    _, metrics = model(make_batch(model.config), generator=torch.Generator().manual_seed(0))
    assert metrics["masked_patches"] == round(ratio * P)
    if ratio > 0:
        assert len({tuple(row.tolist()) for row in mask}) > 1  # a different subset per sample
        assert model.image_mask(2, mask_images=False).sum() == 0
    model.eval()
    assert model.image_mask(5).sum() == 0
    assert model(make_batch(model.config))[1]["masked_patches"] == 0
    assert model.image_mask(5, mask_images=True).sum(1).tolist() == [round(ratio * P)] * 5  # forced on in eval


def test_masked_patches_are_replaced_by_the_mask_token():
    """Patches chosen by the mask do not reach the network: changing their pixels changes nothing."""
    model = tiny(mask_ratio=0.5, dropout=0.0)
    torch.nn.init.normal_(model.track_head.weight, std=0.5)
    b = make_batch(model.config, B=1)
    mask = model.image_mask(1, mask_images=True, generator=torch.Generator().manual_seed(3))  # (1, P)
    p = model.config.patch_size
    g = model.config.image_size // p
    pix_mask = mask.view(1, 1, g, g).repeat_interleave(p, 2).repeat_interleave(p, 3)  # (1, 1, S, S)
    other = dict(b, image=torch.where(pix_mask, torch.rand_like(b["image"]), b["image"]))
    model.eval()
    a = model.predict_tracks(b, mask_images=True, generator=torch.Generator().manual_seed(3))
    c = model.predict_tracks(other, mask_images=True, generator=torch.Generator().manual_seed(3))
    torch.testing.assert_close(a, c, atol=1e-6, rtol=0)
    assert not torch.allclose(model.predict_tracks(b), model.predict_tracks(other), atol=1e-6)


@pytest.mark.parametrize(
    "overrides",
    [
        dict(mask_ratio=0.0),  # the classic check: everything deterministic, both losses must fall
        dict(mask_ratio=0.5, image_loss_weight=0.0),  # with fresh random image masks every step
        dict(mask_ratio=0.0, track_loss="l1"),
    ],
)
def test_tiny_model_overfits_tiny_batch(overrides):
    model = tiny(dropout=0.0, **overrides)
    b = make_batch(model.config, B=4)
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3, weight_decay=0.0)
    # Decayed to zero: at a constant lr the L1 loss oscillates at the end, and where it stops then
    # depended on the torch thread count (float summation order), not on whether the model fits.
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=300)
    gen = torch.Generator().manual_seed(0)
    model.train()
    first = None
    for _ in range(300):
        loss, metrics = model(b, generator=gen)
        first = first if first is not None else metrics
        opt.zero_grad()
        loss.backward()
        opt.step()
        schedule.step()
    print(f"overfit {overrides}: {first} -> {metrics}")
    assert metrics["loss"] < first["loss"] / 10
    assert metrics["track_loss"] < first["track_loss"] / 10


def test_loss_weights_visibility():
    model = tiny(mask_ratio=0.0).eval()
    b = make_batch(model.config)
    loss, m = model(b)
    c = model.config
    assert loss.item() == pytest.approx(c.track_loss_weight * m["track_loss"] + c.image_loss_weight * m["image_loss"])
    # at init the prediction is the query point: the loss is the weighted mean squared displacement
    sq = (b["tracks"] - b["tracks"][:, :, :1]).pow(2).mean(-1)
    w = torch.where(b["vis"], 1.0, c.invisible_weight)
    assert m["track_loss"] == pytest.approx((w * sq).mean().item(), rel=1e-5)
    px = ((b["tracks"] - b["tracks"][:, :, :1]).norm(dim=-1) * c.image_size)[b["vis"]].mean()
    assert m["track_l2_px"] == pytest.approx(px.item(), rel=1e-5)
    # an error at invisible steps only costs invisible_weight as much
    far = dict(b, tracks=b["tracks"].clone())
    far["tracks"][:, :, 1:] += 0.1 * (~b["vis"][:, :, 1:]).unsqueeze(-1)
    delta = model(far)[1]["track_loss"] - m["track_loss"]
    assert delta > 0
    all_vis = dict(far, vis=torch.ones_like(b["vis"]))
    delta_vis = model(all_vis)[1]["track_loss"] - model(dict(b, vis=torch.ones_like(b["vis"])))[1]["track_loss"]
    assert delta == pytest.approx(c.invisible_weight * delta_vis, rel=1e-3)


def test_l1_track_loss_is_the_weighted_mean_absolute_displacement():
    model = tiny(mask_ratio=0.0, track_loss="l1").eval()
    b = make_batch(model.config)
    _, m = model(b)
    abs_err = (b["tracks"] - b["tracks"][:, :, :1]).abs().mean(-1)  # the zero-init head predicts "stay"
    w = torch.where(b["vis"], 1.0, model.config.invisible_weight)
    assert m["track_loss"] == pytest.approx((w * abs_err).mean().item(), rel=1e-5)
    with pytest.raises(ValueError, match="track_loss"):
        TrackTransformerConfig(track_loss="huber")


def test_patchify_roundtrip_matches_patch_embedding_order():
    x = torch.rand(2, 3, 32, 32)
    torch.testing.assert_close(unpatchify(patchify(x, 8), 8), x, atol=0, rtol=0)
    model = tiny()
    w = model.patch_embed.weight.permute(0, 2, 3, 1).reshape(model.config.dim, -1)  # (D, p*p*C) as (py, px, c)
    via_conv = model.patch_embed(x).flatten(2).transpose(1, 2)  # (B, P, D)
    torch.testing.assert_close(via_conv, patchify(x, 8) @ w.T + model.patch_embed.bias, atol=1e-5, rtol=1e-5)


def test_config_round_trip_and_errors():
    cfg = config_from_preset("small", depth=2)
    assert TrackTransformerConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="not_a_field"):
        TrackTransformerConfig.from_dict({**cfg.to_dict(), "not_a_field": 1})
    with pytest.raises(ValueError, match="depth"):
        TrackTransformerConfig.from_dict({"depth": "8"})
    with pytest.raises(ValueError, match="dim"):
        TrackTransformerConfig.from_dict({"dim": True})
    assert TrackTransformerConfig.from_dict({"dropout": 0}).dropout == 0.0  # int for float is fine
    with pytest.raises(ValueError, match="preset"):
        config_from_preset("huge")
    with pytest.raises(ValueError, match="heads"):
        TrackTransformerConfig(dim=30, heads=4)
    assert set(PRESETS) >= {"paper", "small"}


@pytest.mark.parametrize("preset", ["paper", "small"])
def test_presets_size_and_tokens(preset):
    cfg = config_from_preset(preset)
    model = TrackTransformer(cfg).eval()
    n = model.num_parameters()
    print(f"{preset} preset: {n:,} parameters, {cfg.num_tokens} tokens")
    assert cfg.num_tokens == 193
    if preset == "paper":
        assert 5_000_000 < n < 20_000_000
    seen = []
    model.blocks[0].register_forward_hook(lambda mod, inp, out: seen.append(tuple(out.shape)))
    b = make_batch(cfg, B=1)
    out = model.predict(b["image"], b["text_emb"], b["tracks"][:, :, 0])
    assert out.shape == (1, 32, 16, 2)
    assert seen == [(1, 193, cfg.dim)]


def test_bf16_autocast_forward_backward_on_cpu():
    model = tiny()
    b = make_batch(model.config)
    model.train()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        loss, _ = model(b, generator=torch.Generator().manual_seed(0))
        pred = model.predict(b["image"], b["text_emb"], b["tracks"][:, :, 0])
    assert loss.dtype == torch.float32 and torch.isfinite(loss)
    assert pred.dtype == torch.float32 and pred.shape == (3, 4, 8, 2)
    loss.backward()
    assert all(p.grad is None or torch.isfinite(p.grad).all() for p in model.parameters())
    assert model.training  # predict() restored the mode


def test_bad_shapes_give_clear_errors():
    model = tiny()
    b = make_batch(model.config)
    with pytest.raises(ValueError, match="tracks"):
        model(dict(b, tracks=b["tracks"][:, :, :5]))
    with pytest.raises(ValueError, match="image"):
        model(dict(b, image=b["image"][:, :, :16]))
