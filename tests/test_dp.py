"""Diffusion Policy and ATM-DP: the U-Net, the chunk windows, EMA, DDIM acting, and both in the tiny benchmark."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from anytraj.benchmark.config import benchmark_config
from anytraj.benchmark.pipeline import run_benchmark
from anytraj.data.format import Dataset
from anytraj.data.policy_windows import Normalizer, PolicyWindowConfig
from anytraj.policies import load_policy, policy_config, train_policy
from anytraj.policies.dp.configuration_dp import DiffusionPolicyConfig
from anytraj.policies.dp.modeling_dp import ema_decay, ema_update
from anytraj.policies.dp.policy import ChunkWindowDataset, DiffusionPolicy
from anytraj.policies.dp.unet1d import ConditionalUnet1D

TINY_DP = {"spatial_dim": 32, "spatial_depth": 1, "spatial_heads": 2, "temporal_dim": 32, "head_hidden": 64,
           "unet_width": 16, "step_embed_dim": 16, "dropout": 0.0}  # fmt: skip


@pytest.fixture(scope="module")
def dp_policies(tiny_dataset, tiny_policies, tiny_train_config, tmp_path_factory) -> dict:
    """DP and ATM-DP (on the session's tiny track transformer) trained for 6 steps: their checkpoints."""
    root = tmp_path_factory.mktemp("dp")
    dp = train_policy("dp", tiny_dataset, tiny_train_config(root / "dp", 6), labeled_per_task=1, overrides=TINY_DP)
    atm_dp = train_policy("atm_dp", tiny_dataset, tiny_train_config(root / "atm_dp", 6), labeled_per_task=1,
                          upstream={"track_transformer": tiny_policies["tt"]}, overrides=TINY_DP)  # fmt: skip
    return {"dp": dp.last_path, "atm_dp": atm_dp.last_path}


def test_the_unet_keeps_the_chunk_shape_and_reads_its_condition_and_step():
    torch.manual_seed(0)
    unet = ConditionalUnet1D(action_dim=4, cond_dim=10, dims=[16, 32, 64], step_embed_dim=16, kernel=5, groups=8)
    x, cond = torch.randn(3, 16, 4), torch.randn(3, 10)
    steps = torch.tensor([0, 50, 99])
    out = unet(x, steps, cond)
    assert out.shape == (3, 16, 4)
    assert not torch.allclose(out, unet(x, steps, cond + 1.0))  # FiLM: the condition changes the output
    assert not torch.allclose(out, unet(x, steps + 1, cond))  # and so does the diffusion step
    # samples are independent (GroupNorm, no batch statistics)
    assert torch.allclose(unet(x[:1], steps[:1], cond[:1]), out[:1], atol=1e-5)


def test_the_config_refuses_shapes_the_unet_cannot_take():
    with pytest.raises(ValueError, match="pred_horizon 12 must be divisible by 2"):
        DiffusionPolicyConfig(pred_horizon=12, unet_levels=4)
    with pytest.raises(ValueError, match="action_steps 20 exceeds pred_horizon 16"):
        DiffusionPolicyConfig(action_steps=20)
    with pytest.raises(ValueError, match="unet_width 12 must be a multiple of norm_groups 8"):
        DiffusionPolicyConfig(unet_width=12)
    with pytest.raises(ValueError, match="vision_encoder must be one of"):
        DiffusionPolicyConfig(vision_encoder="resnet50")
    small = policy_config("dp", "small")
    assert small.frame_history == 2 and small.unet_dims == [64, 128, 256] and small.bc_mode
    assert policy_config("atm_dp", "paper").unet_dims == [256, 512, 1024] and not policy_config("atm_dp").bc_mode
    # every preset's encoder is Chi et al.'s; "paper" is the full-width ResNet-18
    assert small.vision_encoder == "resnet18_gn" and policy_config("dp", "paper").resnet_width == 64
    # a config from before the field (the first mw10 entries' checkpoints) keeps BC's ViT encoder
    assert DiffusionPolicyConfig.from_dict({"bc_mode": True}).vision_encoder == "track_policy"


def test_the_resnet_is_resnet18_with_group_norm_and_its_keypoints_follow_the_image():
    from anytraj.policies.dp.resnet_gn import ResNet18GN, SpatialSoftmax

    torch.manual_seed(0)
    net = ResNet18GN(width=64)
    convs = [m for m in net.modules() if isinstance(m, torch.nn.Conv2d)]
    assert len(convs) == 1 + 16 + 3 + 1  # stem, 8 blocks x 2, 3 projections, the keypoint maps
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in net.modules())
    assert {m.num_groups * 16 == m.num_channels for m in net.modules() if isinstance(m, torch.nn.GroupNorm)} == {True}
    # ResNet-18's trunk has 11.2 M parameters (torchvision's, without its classifier and BatchNorms' buffers)
    trunk = sum(p.numel() for p in net.trunk.parameters())
    assert abs(trunk - 11_176_512) < 1_000
    assert net(torch.rand(2, 3, 128, 128)).shape == (2, 64)
    # the spatial softmax: the expected position of a keypoint map is where its activation peaks
    pool = SpatialSoftmax(channels=1, keypoints=1)
    with torch.no_grad():
        pool.to_keypoints.weight.fill_(50.0)
        pool.to_keypoints.bias.zero_()
    maps = torch.zeros(1, 1, 5, 9)
    maps[0, 0, 1, 6] = 1.0  # row 1 of 5 (y = -0.5), column 6 of 9 (x = 0.5)
    torch.testing.assert_close(pool(maps), torch.tensor([[0.5, -0.5]]), atol=1e-4, rtol=0)


def test_the_resnet_condition_reads_the_instruction_and_atm_dp_its_tracks(dp_policies):
    torch.manual_seed(0)
    for name, tracks_read in (("dp", False), ("atm_dp", True)):
        policy = load_policy(dp_policies[name])
        c = policy.config
        assert c.vision_encoder == "resnet18_gn" and not hasattr(policy.net, "encoder")
        frames = torch.randn(2, c.frame_history, c.frame_dim)
        proprio = torch.randn(2, c.frame_history, c.proprio_dim)
        tracks = torch.rand(2, c.num_views, c.num_points, c.track_length, 2)
        text = torch.randn(2, c.text_dim)
        with torch.no_grad():
            cond = policy.net.condition(frames, proprio, tracks, text)
            assert cond.shape == (2, policy.net.cond_dim)
            assert not torch.allclose(cond, policy.net.condition(frames, proprio, tracks, text + 1))
            moved = policy.net.condition(frames, proprio, tracks + 0.1, text)
        assert torch.allclose(cond, moved) is not tracks_read


def test_diffusion_policy_trains_by_chi_et_al_s_optimizer_recipe():
    from anytraj.policies import policy_train_config, register_policy

    dp = policy_train_config("x", "dp")
    assert (dp.lr, dp.warmup_steps, dp.weight_decay, tuple(dp.betas)) == (1e-4, 500, 1e-6, (0.95, 0.999))
    assert policy_train_config("x", "dp", lr=3e-4).lr == 3e-4  # an explicit value wins
    bc = policy_train_config("x", "bc")
    assert (bc.lr, bc.warmup_epochs, bc.warmup_steps) == (5e-4, 0.0, None)  # the shared defaults
    with pytest.raises(ValueError, match=r"training recipe fields \['epochs'\] are not among"):
        register_policy("dp_bad_recipe", DiffusionPolicy, training={"epochs": 3})


def test_a_chunk_is_the_next_actions_with_the_last_one_repeated(tiny_dataset):
    with Dataset(tiny_dataset) as ds:
        demo, views = ds.mask("labeled")[0], ds.views()
        ep = ds.episode(demo)
    norm = Normalizer(np.zeros(4, np.float32), np.ones(4, np.float32))
    proprio_norm = Normalizer(np.zeros(8, np.float32), np.ones(8, np.float32))
    data = ChunkWindowDataset(tiny_dataset, [demo], views, None, {ep.instruction: np.zeros(384)},
                              norm, proprio_norm, PolicyWindowConfig(frame_history=2, augment=False),
                              pred_horizon=16)  # fmt: skip
    T = ep.length
    first, last = data[0], data[T - 3]
    assert first["images"].shape[0] == 2 and first["action_chunk"].shape == (16, 4)
    np.testing.assert_array_equal(first["action_chunk"].numpy(), ep.actions[:16])
    tail = last["action_chunk"].numpy()  # t = T-3: three real actions, then the last one repeated
    np.testing.assert_array_equal(tail[:3], ep.actions[T - 3 :])
    np.testing.assert_array_equal(tail[3:], np.repeat(ep.actions[-1:], 13, axis=0))


def test_the_ema_decay_is_diffusers_and_the_average_is_exact():
    from diffusers.training_utils import EMAModel

    config = DiffusionPolicyConfig()
    reference = EMAModel([torch.nn.Parameter(torch.zeros(1))], power=0.75, inv_gamma=1.0, decay=0.9999,
                         min_decay=0.0, use_ema_warmup=True)  # fmt: skip
    for step in (0, 1, 2, 10, 1000, 10**7):
        assert math.isclose(ema_decay(step, config), reference.get_decay(step + 1), rel_tol=1e-12, abs_tol=1e-15)
    average, model = torch.nn.Linear(2, 2), torch.nn.Linear(2, 2)
    before = average.weight.detach().clone()
    ema_update(average, model, 0.75)
    torch.testing.assert_close(average.weight, 0.75 * before + 0.25 * model.weight.detach())


def test_training_keeps_an_ema_copy_that_acts_and_is_saved(dp_policies, tiny_train_config, tiny_dataset, tmp_path):
    policy = load_policy(dp_policies["dp"])
    assert isinstance(policy, DiffusionPolicy) and policy.acting_net is policy.ema
    assert int(policy.ema_step) == 6  # one EMA update per training step
    live = dict(policy.net.named_parameters())
    moved = [n for n, p in policy.ema.named_parameters() if not torch.equal(p, live[n])]
    assert moved, "the EMA copy equals the trained weights: it was never averaged"
    assert all(not p.requires_grad for p in policy.ema.parameters())
    # the [-1, 1] action range is the training actions' (normalized) min / max
    assert (policy.net.action_low < 0).all() and (policy.net.action_high > 0).all()
    torch.testing.assert_close(policy.ema.action_low, policy.net.action_low)
    # only what DP runs holds parameters: BC's temporal decoder and action head are gone
    names = [n for n, _ in policy.net.named_parameters()]
    assert not any(n.startswith(("encoder.temporal", "encoder.action_head")) for n in names)
    # resuming a finished run changes nothing, and the EMA step count survives
    again = train_policy("dp", tiny_dataset, tiny_train_config(dp_policies["dp"].parent, 6), labeled_per_task=1,
                         overrides=TINY_DP, resume=True)  # fmt: skip
    assert int(load_policy(again.last_path).ema_step) == 6


def _episode_actions(policy, tiny_dataset, steps: int = 20) -> np.ndarray:
    with Dataset(tiny_dataset) as ds:
        ep = ds.episode(ds.demo_names[0])
    policy.reset(ep.instruction)
    return np.stack([policy.select_action({k: v[t] for k, v in ep.obs.items()}) for t in range(steps)])


@pytest.mark.parametrize("name", ["dp", "atm_dp"])
def test_acting_denoises_a_chunk_every_action_steps_and_is_repeatable(name, dp_policies, tiny_dataset):
    policy = load_policy(dp_policies[name])
    policy.precision = "fp32"  # counted below: a measured default would time its first step in both
    calls = []
    sample = policy.sample_chunk
    policy.sample_chunk = lambda cond, generator=None: calls.append(cond) or sample(cond, generator)
    first = _episode_actions(policy, tiny_dataset, steps=20)
    assert len(calls) == 3  # steps 0, 8 and 16 with action_steps 8
    assert first.shape == (20, 4) and np.isfinite(first).all() and np.abs(first).max() <= 1.0
    np.testing.assert_array_equal(_episode_actions(policy, tiny_dataset, steps=20), first)  # reseeded per episode
    assert (name == "atm_dp") == ("tracks" in policy.extras())


@pytest.mark.parametrize("name", ["dp", "atm_dp"])
def test_the_closed_loop_condition_equals_the_training_windows(name, dp_policies, tiny_dataset, monkeypatch):
    """Incremental frame encodings (one frame per step, the first repeated at the start) give the same
    U-Net condition as the training windows built from the dataset, for every step of an episode."""
    from anytraj.policies.atm.track_cache import build_track_cache

    # Both paths at one precision: the closed loop would take bf16 on a CPU with native bf16, the windows fp32.
    monkeypatch.setenv("ANYTRAJ_INFERENCE_PRECISION", "fp32")
    policy = load_policy(dp_policies[name])
    with Dataset(tiny_dataset) as ds:
        demo = ds.demo_names[0]
        ep = ds.episode(demo)
    conds = []
    policy.sample_chunk = lambda cond, generator=None: conds.append(cond) or torch.zeros(1, 16, 4)
    policy.config.action_steps = 1  # denoise at every step, so that every step's condition is seen
    policy.reset(ep.instruction)
    for t in range(ep.length):
        policy.select_action({k: v[t] for k, v in ep.obs.items()})
    text = {ep.instruction: policy.embed(ep.instruction)}
    cache = None
    if policy.track_model is not None:
        cache = build_track_cache(policy.track_model, tiny_dataset, [demo], policy.views, text, 32, progress=False)
    windows = ChunkWindowDataset(tiny_dataset, [demo], policy.views, cache, text, policy.action_norm,
                                 policy.proprio_norm, PolicyWindowConfig(frame_history=2, augment=False),
                                 allow_action_free=True, proprio_keys=policy.runtime["proprio_keys"],
                                 pred_horizon=16)  # fmt: skip
    batch = torch.utils.data.default_collate([windows[t] for t in range(ep.length)])
    with torch.no_grad():
        expected = policy._encode_window(policy.ema, batch)
    torch.testing.assert_close(torch.cat(conds), expected, atol=1e-5, rtol=1e-5)


def test_missing_track_transformer_and_bad_batches_say_what_is_wrong(tiny_dataset, tiny_train_config, dp_policies,
                                                                      tmp_path):  # fmt: skip
    with pytest.raises(ValueError, match="ATM-DP needs a trained track transformer"):
        train_policy("atm_dp", tiny_dataset, tiny_train_config(tmp_path / "x", 1), labeled_per_task=1,
                     overrides=TINY_DP)  # fmt: skip
    policy = load_policy(dp_policies["dp"])
    batch = {"images": torch.zeros(2, 2, 2, 3, 64, 64), "proprio": torch.zeros(2, 2, 8),
             "text_emb": torch.zeros(2, 384), "action_chunk": torch.zeros(2, 8, 4)}  # fmt: skip
    with pytest.raises(ValueError, match=r"'action_chunk' must be \(B, pred_horizon, action_dim\) = \(2, 16, 4\)"):
        policy(batch)
    batch |= {"images": torch.zeros(2, 1, 2, 3, 64, 64), "proprio": torch.zeros(2, 1, 8)}
    with pytest.raises(ValueError, match="reads exactly 2"):
        policy(batch)


@pytest.mark.e2e
def test_tiny_benchmark_runs_dp_and_atm_dp(tiny_dataset, tiny_tracks, tmp_path):
    cfg = benchmark_config("tiny", methods=["dp", "atm_dp"], seeds=1, dataset=tiny_dataset, labeled_per_task=1,
                           policy_overrides={"unet_width": 16, "step_embed_dim": 16})  # fmt: skip
    results = run_benchmark(cfg, tmp_path / "run", progress=False)
    assert list(results["methods"]) == ["dp", "atm_dp"]
    for method in results["methods"].values():
        assert set(method["seeds"]["0"]["tasks"]) == {"reach", "button-press-topdown"}
    stages = {s["name"] for s in results["stages"]}
    assert "track_transformer" in stages and "seed0/atm_dp/train" in stages
    for name in ("dp", "atm_dp"):
        assert type(load_policy(tmp_path / "run" / "policies" / "seed0" / name / "last")) is DiffusionPolicy
    assert "atm_dp" in (tmp_path / "run" / "report.md").read_text()


@pytest.mark.parametrize("name", ["dp", "atm_dp"])
def test_the_first_step_measurement_leaves_the_denoising_as_it_was(name, dp_policies, tiny_dataset, native_bf16):
    """The measured default precision times the first step twice over from the same state (queue, frame
    history, the sampling generator): the episode's actions are those of the precision chosen, set by hand."""
    measured = load_policy(dp_policies[name])
    acted = _episode_actions(measured, tiny_dataset, steps=10)
    by_hand = load_policy(dp_policies[name])
    by_hand.precision = measured.precision
    np.testing.assert_array_equal(_episode_actions(by_hand, tiny_dataset, steps=10), acted)
    chosen = [e["choice"] for k, e in json.loads(native_bf16.read_text()).items() if "DiffusionPolicy" in k]
    assert chosen == [measured.precision]
