"""Track-guided policy: shapes over every variant, temporal causality, BC mode, overfitting, config, presets."""

from __future__ import annotations

import itertools

import pytest
import torch

from anytraj.policies.common.configuration_track_policy import PRESETS, TrackPolicyConfig, policy_config_from_preset
from anytraj.policies.common.modeling_track_policy import TrackPolicy

TINY = dict(
    image_size=16,
    num_views=2,
    patch_size=8,
    stem_channels=8,
    frame_history=3,
    proprio_dim=5,
    action_dim=4,
    text_dim=12,
    num_points=4,
    track_horizon=16,
    track_length=8,
    spatial_dim=32,
    spatial_depth=2,
    spatial_heads=2,
    spatial_head_dim=0,
    temporal_dim=16,
    temporal_depth=2,
    temporal_heads=2,
    temporal_head_dim=0,
    dropout=0.0,
    head_hidden=32,
    head_layers=1,
)


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """These models are tiny: one intra-op thread is faster, and much faster when other jobs share the CPU."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def tiny_config(**overrides) -> TrackPolicyConfig:
    return TrackPolicyConfig(**{**TINY, **overrides})


def tiny(**overrides) -> TrackPolicy:
    torch.manual_seed(0)
    return TrackPolicy(tiny_config(**overrides))


def make_batch(c: TrackPolicyConfig, B: int = 2, T: int | None = None, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    T = c.frame_history if T is None else T
    S, V, K = c.image_size, c.num_views, c.num_points
    return {
        "images": torch.rand(B, T, V, 3, S, S, generator=g),
        "proprio": torch.randn(B, T, c.proprio_dim, generator=g),
        "tracks": torch.rand(B, T, V, K, c.track_horizon, 2, generator=g),
        "text_emb": torch.randn(B, c.text_dim, generator=g),
        "actions": torch.rand(B, T, c.action_dim, generator=g) * 2 - 1,
    }


FLAGS = list(itertools.product([False, True], repeat=4))


@pytest.mark.parametrize(("early_fusion", "late_fusion", "use_proprio", "bc_mode"), FLAGS)
def test_shapes_for_every_variant(early_fusion, late_fusion, use_proprio, bc_mode):
    flags = dict(early_fusion=early_fusion, late_fusion=late_fusion, use_proprio=use_proprio, bc_mode=bc_mode)
    for L, T, V in itertools.product([4, 8, 16], [1, 3], [1, 2]):
        model = tiny(track_length=L, frame_history=T, num_views=V, **flags)
        b = make_batch(model.config, B=2, T=T)
        loss, metrics = model(b)
        assert loss.ndim == 0 and torch.isfinite(loss)
        assert set(metrics) == {"loss", "action_mse"} and all(isinstance(v, float) for v in metrics.values())
        actions = model.predict_actions({k: v for k, v in b.items() if k != "actions"})
        assert actions.shape == (2, T, 4) and actions.dtype == torch.float32
    loss.backward()  # the last variant's graph reaches every used parameter
    unused = [n for n, p in model.named_parameters() if p.grad is None]
    assert not unused, unused


def test_temporal_decoder_is_causal():
    model = tiny(frame_history=3).eval()
    b = make_batch(model.config, B=2, T=3)
    base = model.predict_actions(b)
    for key in ("images", "proprio", "tracks"):
        later = dict(b, **{key: b[key].clone()})
        later[key][:, 2] = torch.rand_like(later[key][:, 2])  # change step 2 only
        out = model.predict_actions(later)
        torch.testing.assert_close(out[:, :2], base[:, :2], atol=0, rtol=0)  # steps 0, 1 untouched
        assert (out[:, 2] - base[:, 2]).abs().max() > 1e-6, key  # step 2 did change

        earlier = dict(b, **{key: b[key].clone()})
        earlier[key][:, 0] = torch.rand_like(earlier[key][:, 0])  # change step 0 only
        out = model.predict_actions(earlier)
        assert (out[:, 1:] - base[:, 1:]).abs().amax(dim=(0, 2)).min() > 1e-7, key  # both later steps change
    # a window's prefix gives the same actions as the window (learned positions, causal mask)
    prefix = {k: (v[:, :2] if v.ndim > 2 else v) for k, v in b.items()}
    torch.testing.assert_close(model.predict_actions(prefix), base[:, :2], atol=1e-6, rtol=1e-5)


def test_temporal_mask_is_block_causal():
    model = tiny(use_proprio=True)
    m = model.temporal_mask(3)  # 3 steps x 3 tokens
    assert m.shape == (9, 9) and m.dtype == torch.bool
    expected = torch.tensor([[1, 0, 0], [1, 1, 0], [1, 1, 1]], dtype=torch.bool).repeat_interleave(3, 0)
    assert torch.equal(m, expected.repeat_interleave(3, 1))


@pytest.mark.parametrize("early_fusion", [False, True])
def test_bc_mode_ignores_tracks_and_reads_text(early_fusion):
    model = tiny(bc_mode=True, early_fusion=early_fusion).eval()
    b = make_batch(model.config)
    base = model.predict_actions(b)
    zeros = dict(b, tracks=torch.zeros_like(b["tracks"]))
    torch.testing.assert_close(model.predict_actions(zeros), base, atol=0, rtol=0)
    no_tracks = {k: v for k, v in b.items() if k != "tracks"}
    torch.testing.assert_close(model.predict_actions(no_tracks), base, atol=0, rtol=0)
    other_text = dict(b, text_emb=torch.randn_like(b["text_emb"]))
    assert (model.predict_actions(other_text) - base).abs().max() > 1e-6


def test_track_policy_ignores_text_and_reads_tracks():
    model = tiny().eval()
    b = make_batch(model.config)
    base = model.predict_actions(b)
    other_text = dict(b, text_emb=torch.randn_like(b["text_emb"]))
    torch.testing.assert_close(model.predict_actions(other_text), base, atol=0, rtol=0)
    no_text = {k: v for k, v in b.items() if k != "text_emb"}
    torch.testing.assert_close(model.predict_actions(no_text), base, atol=0, rtol=0)
    other_tracks = dict(b, tracks=torch.rand_like(b["tracks"]))
    assert (model.predict_actions(other_tracks) - base).abs().max() > 1e-6
    # only the first track_length steps are read
    tail = dict(b, tracks=b["tracks"].clone())
    tail["tracks"][:, :, :, :, model.config.track_length :] = 5.0
    torch.testing.assert_close(model.predict_actions(tail), base, atol=0, rtol=0)


def test_action_mask_excludes_padding_steps():
    model = tiny().eval()
    b = make_batch(model.config)
    mask = torch.tensor([[True, True, False], [True, False, False]])
    loss, _ = model(dict(b, action_mask=mask))
    changed = dict(b, actions=b["actions"].clone(), action_mask=mask)
    changed["actions"][~mask] = 100.0
    loss_changed, _ = model(changed)
    torch.testing.assert_close(loss_changed, loss)
    pred = model.predict_actions(b)
    expected = (pred - b["actions"]).pow(2).mean(-1)[mask].mean()
    torch.testing.assert_close(loss, expected)


def test_overfits_tiny_data():
    torch.manual_seed(0)
    model = TrackPolicy(tiny_config(frame_history=2, stem_channels=0, spatial_depth=1, temporal_depth=1))
    b = make_batch(model.config, B=4, T=2, seed=1)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3, weight_decay=0.0)
    first = None
    for _ in range(150):
        loss, metrics = model(b)
        opt.zero_grad()
        loss.backward()
        opt.step()
        first = metrics["loss"] if first is None else first
    final, _ = model.eval()(b)
    assert final.item() < first / 10, (first, final.item())


def test_same_seed_same_model_and_outputs():
    a, b = tiny(), tiny()
    sa, sb = a.state_dict(), b.state_dict()
    assert sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)
    batch = make_batch(a.config)
    torch.testing.assert_close(a.predict_actions(batch), b.predict_actions(batch), atol=0, rtol=0)
    la, _ = a(batch)
    lb, _ = b(batch)
    assert la.item() == lb.item()


def test_config_round_trip_and_errors():
    c = tiny_config(bc_mode=True, track_length=4)
    assert TrackPolicyConfig.from_dict(c.to_dict()) == c
    with pytest.raises(ValueError, match=r"unknown TrackPolicyConfig field.*'spatial_width'"):
        TrackPolicyConfig.from_dict({**c.to_dict(), "spatial_width": 3})
    with pytest.raises(ValueError, match="early_fusion must be bool"):
        TrackPolicyConfig.from_dict({"early_fusion": 1})
    with pytest.raises(ValueError, match="track_length 32 exceeds track_horizon 16"):
        TrackPolicyConfig(track_length=32)
    with pytest.raises(ValueError, match="unknown track policy preset"):
        policy_config_from_preset("huge")
    assert policy_config_from_preset("small", bc_mode=True).bc_mode


def test_wrong_batch_gives_clear_errors():
    model = tiny(num_views=2)
    b = make_batch(model.config)
    with pytest.raises(ValueError, match="images has 1 views, the policy was built for 2"):
        model(dict(b, images=b["images"][:, :, :1]))
    with pytest.raises(ValueError, match="tracks has 1 views, the policy was built for 2"):
        model(dict(b, tracks=b["tracks"][:, :, :1]))
    with pytest.raises(ValueError, match="images has 4 timesteps, the policy was built for 1 to 3"):
        model(make_batch(model.config, T=4))
    with pytest.raises(ValueError, match="proprio must be"):
        model(dict(b, proprio=b["proprio"][..., :2]))
    with pytest.raises(ValueError, match="batch has no 'actions'"):
        model({k: v for k, v in b.items() if k != "actions"})
    with pytest.raises(ValueError, match="tracks has 4 steps per track, the policy uses the first 8"):
        model(dict(b, tracks=b["tracks"][:, :, :, :, :4]))
    with pytest.raises(ValueError, match="images must be float"):
        model(dict(b, images=(b["images"] * 255).to(torch.uint8)))


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_presets_build_and_run(name):
    torch.manual_seed(0)
    c = policy_config_from_preset(name)
    model = TrackPolicy(c).eval()
    print(f"track policy preset {name!r}: {model.num_parameters():,} parameters, {c.num_spatial_tokens} spatial tokens")
    b = make_batch(c, B=1, T=2)
    assert model.predict_actions(b).shape == (1, 2, c.action_dim)
    assert model.num_parameters() > 0


def test_relative_track_encoding_separates_position_and_motion():
    model = TrackPolicy(tiny_config(track_encoding="relative", track_motion_scale=10.0))
    start = torch.rand(3, 4, 1, 2)  # (B, K, 1, 2)
    still = start.expand(3, 4, 8, 2)
    encoded = model.encode_tracks(still)
    assert torch.allclose(encoded[..., 0, :], start[..., 0, :] - 0.5)
    assert torch.count_nonzero(encoded[..., 1:, :]) == 0  # a point that stays still has no motion input
    moved = still.clone()
    moved[..., 3, 0] += 0.02
    assert torch.allclose(model.encode_tracks(moved)[..., 3, 0], torch.full((3, 4), 0.2), atol=1e-5)
    absolute = TrackPolicy(tiny_config(track_encoding="absolute"))
    assert torch.equal(absolute.encode_tracks(moved), moved)
    with pytest.raises(ValueError, match="track_encoding"):
        tiny_config(track_encoding="polar")
