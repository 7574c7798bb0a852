"""Policy end to end on the tiny dataset: train ATM and BC, load in a fresh process, act, evaluate."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest
import safetensors.torch
import torch

from anytraj import load_policy
from anytraj.data.format import Dataset
from anytraj.data.policy_windows import Normalizer, PolicyWindowConfig, PolicyWindowDataset
from anytraj.envs import make
from anytraj.policies import labeled_demos, train_policy


@pytest.fixture(scope="module")
def policies(tiny_policies):
    return tiny_policies


def test_run_folder_is_self_contained(policies):
    meta = json.loads((policies["atm"] / "config.json").read_text())
    assert meta["policy"] == "atm" and "method" not in meta and meta["track_transformer"] == "../track_transformer"
    assert (policies["atm"].parent / "track_transformer" / "model.safetensors").exists()
    assert json.loads((policies["bc"] / "config.json").read_text())["track_transformer"] is None
    assert set(meta["normalization"]) >= {"actions", "proprio"}


def test_select_action_is_deterministic_and_in_range(policies):
    env = make("metaworld", "reach", image_size=64)
    for kind in ("atm", "bc"):
        runs = []
        for _ in range(2):
            policy = load_policy(policies[kind])
            policy.reset(env.instruction)
            obs, _ = env.reset(seed=11)
            actions = []
            for _ in range(4):
                actions.append(policy.select_action(obs))
                obs, *_ = env.step(actions[-1])
            runs.append(np.stack(actions))
        np.testing.assert_array_equal(runs[0], runs[1])
        assert runs[0].shape == (4, 4) and np.all(np.abs(runs[0]) <= 1)
        assert policy.policy_type == kind
    assert policy.extras() == {}  # BC shows no tracks
    atm = load_policy(policies["atm"])
    atm.reset(env.instruction)
    atm.select_action(env.reset(seed=11)[0])
    assert atm.extras()["tracks"].shape == (2, 32, 16, 2) and atm.last_tracks is atm.extras()["tracks"]


def test_checkpoint_loads_in_a_fresh_process_and_evaluates(policies, tmp_path):
    out = tmp_path / "eval.json"
    args = [sys.executable, "-m", "anytraj.cli", "eval", str(policies["atm"]), "--tasks", "reach", "--episodes", "1",
            "--horizon", "6", "--videos", "1", "--out", str(out)]  # fmt: skip
    proc = subprocess.run(args, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    result = json.loads(out.read_text())
    assert result["tasks"]["reach"]["episodes"] == 1 and result["method"] == "atm"
    assert result["episodes"][0]["video"] and (tmp_path / "eval").exists()


def test_views_that_do_not_match_give_a_clear_error(policies):
    policy = load_policy(policies["bc"])
    policy.reset("reach the goal")
    with pytest.raises(ValueError, match="eye_in_hand_rgb"):
        policy.select_action(
            {
                "agentview_rgb": np.zeros((64, 64, 3), np.uint8),
                "joint_states": np.zeros(7),
                "gripper_states": np.zeros(1),
            }
        )


def test_atm_needs_a_track_transformer(tiny_dataset, tiny_train_config, tmp_path):
    with pytest.raises(ValueError, match="--tracks-ckpt"):
        train_policy("atm", tiny_dataset, tiny_train_config(tmp_path, 1), labeled_per_task=1)


def test_held_out_selection_keeps_the_epoch_of_lowest_action_error(tiny_dataset, tmp_path):
    """--valid-split: every epoch's held-out action error (the offline evaluation's own number) is logged,
    best/ is the epoch with the lowest, and early stopping may end the run; a split that holds a training
    episode, or does not exist, is refused before anything is written."""
    from anytraj.evaluation.policy_offline import offline_action_errors
    from anytraj.training.config import TrainConfig

    tiny = {"spatial_dim": 32, "spatial_depth": 1, "spatial_heads": 2, "temporal_dim": 32, "temporal_depth": 1,
            "temporal_heads": 2, "head_hidden": 64, "frame_history": 2}  # fmt: skip
    cfg = TrainConfig(out_dir=str(tmp_path / "bc"), epochs=4, batch_size=8, lr=1e-3, warmup_steps=1,
                      precision="fp32", progress=False, tensorboard=False, early_stop_patience=2)  # fmt: skip
    result = train_policy("bc", tiny_dataset, cfg, labeled_per_task=1, overrides=tiny,
                          valid_split="action_free")  # fmt: skip
    losses = [h["valid/loss"] for h in result.history if "valid/loss" in h]
    assert 2 <= len(losses) <= 4 and result.best_metric == min(losses)
    assert result.stopped_early == (len(losses) < 4)
    errors = offline_action_errors(result.best_path, tiny_dataset, "action_free")["all"]
    assert errors["mse"] == pytest.approx(result.best_metric, rel=1e-6)
    # the constant training-mean action on the same frames, computed here from the stored actions
    norm = load_policy(result.best_path).action_norm
    with Dataset(tiny_dataset) as ds:
        actions = np.concatenate([norm.normalize(ds.episode(d).actions) for d in ds.mask("action_free")])
    assert errors["frames"] == len(actions)
    assert errors["mse_mean_action"] == pytest.approx(float((actions**2).mean()), rel=1e-5)
    assert json.loads((result.best_path / "config.json").read_text())["validation"]["split"] == "action_free"
    for split, message in (("train", "holds training episode"), ("nope", "nope")):
        with pytest.raises(ValueError, match=message):
            train_policy("bc", tiny_dataset, replace(cfg, out_dir=str(tmp_path / split)), labeled_per_task=1,
                         overrides=tiny, valid_split=split)  # fmt: skip
        assert not (tmp_path / split).exists()


def test_random_shift_moves_images_and_cached_tracks_together(tiny_dataset):
    with Dataset(tiny_dataset) as ds:
        demos = labeled_demos(ds, 1)[:1]
        T = ds.length(demos[0])
        instruction = str(ds.attrs(demos[0])["instruction"])
    rng = np.random.default_rng(0)
    cache = {demos[0]: rng.uniform(0.2, 0.8, size=(T, 2, 32, 16, 2)).astype(np.float32)}
    norm = Normalizer(np.zeros(8, np.float32), np.ones(8, np.float32))
    cfg = PolicyWindowConfig(frame_history=2, augment=False, color_jitter=False)
    args = (tiny_dataset, demos, ["agentview", "eye_in_hand"], cache, {instruction: np.zeros(4)})
    plain = PolicyWindowDataset(*args, Normalizer(np.zeros(4, np.float32), np.ones(4, np.float32)), norm, cfg)
    shifted = PolicyWindowDataset(
        *args, Normalizer(np.zeros(4, np.float32), np.ones(4, np.float32)), norm, replace(cfg, augment=True)
    )
    a, b = plain[10], shifted[10]
    for v in range(2):
        delta = (b["tracks"][:, v] - a["tracks"][:, v]).reshape(-1, 2)
        dx, dy = (delta[0] * 64).round().int().tolist()
        assert torch.allclose(delta, delta[0].expand_as(delta), atol=1e-6)
        # The image moved by the same pixels: compare the interior, away from the replicated border.
        img_a, img_b = a["images"][:, v], b["images"][:, v]
        assert torch.equal(img_b[..., 8 + dy : 56 + dy, 8 + dx : 56 + dx], img_a[..., 8:56, 8:56])


def _alive(kind: type) -> int:
    import gc

    gc.collect()
    return sum(isinstance(o, kind) for o in gc.get_objects())


def test_an_evaluation_or_collection_in_this_process_keeps_no_policy_or_simulator(policies, tmp_path):
    """evaluate() and collect() with workers=1 run their units here: once they return, every policy and
    simulator they made is gone (they used to stay in module caches: a test session or a notebook running
    many benchmarks grew by hundreds of MB per run)."""
    from anytraj.envs.collect import CollectConfig, collect
    from anytraj.envs.metaworld.env import MetaWorldEnv
    from anytraj.evaluation.rollout import EvalConfig, evaluate
    from anytraj.policies.base import Policy

    policies_before, envs_before = _alive(Policy), _alive(MetaWorldEnv)
    for kind in ("atm", "bc", "atm"):  # the same policy again: loaded afresh, nothing kept
        cfg = EvalConfig(tasks=["reach", "button-press-topdown"], episodes=2, horizon=3)
        result = evaluate(policies[kind], cfg, workers=1, progress=False)
        assert result["tasks"]["reach"]["episodes"] == 2
        assert (_alive(Policy), _alive(MetaWorldEnv)) == (policies_before, envs_before), kind
    collect(tmp_path / "d.h5", CollectConfig(tasks=["reach"], episodes_per_task=1, labeled_per_task=1, image_size=32),
            progress=False)  # fmt: skip
    assert _alive(MetaWorldEnv) == envs_before


def test_train_policy_keeps_snapshots_that_load_like_last(tiny_dataset, tmp_path):
    """`train-policy --snapshot-epochs`: epoch_NNNN/ beside last/, the weights at that epoch's end, loadable as a
    policy (a learning-curve study evaluates them); the final epoch's snapshot is last/."""
    from anytraj.cli import main

    out = tmp_path / "bc"
    args = ["train-policy", tiny_dataset, "--bc", "--out", str(out), "--labeled-per-task", "1", "--epochs", "3",
            "--batch-size", "8", "--snapshot-epochs", "3,1", "--no-tensorboard", "--quiet", "--precision", "fp32",
            "--set", "spatial_dim=32", "--set", "spatial_depth=1", "--set", "temporal_dim=32", "--set",
            "temporal_depth=1"]  # fmt: skip
    assert main(args) == 0
    assert sorted(p.name for p in out.glob("epoch_*")) == ["epoch_0001", "epoch_0003"]
    # tensors, not bytes: safetensors writes its header's metadata in hash order, which differs between two saves
    weights = {name: safetensors.torch.load_file(str(out / name / "model.safetensors")) for name in ("epoch_0001",
               "epoch_0003", "last")}  # fmt: skip
    assert all(torch.equal(weights["epoch_0003"][k], weights["last"][k]) for k in weights["last"])
    assert not all(torch.equal(weights["epoch_0001"][k], weights["last"][k]) for k in weights["last"])
    assert load_policy(out / "epoch_0001").policy_type == "bc"
    assert json.loads((out / "last" / "config.json").read_text())["training"]["config"]["snapshot_epochs"] == [1, 3]
