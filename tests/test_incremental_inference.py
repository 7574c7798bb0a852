"""Closed-loop inference encodes only the newest frame: it must act exactly as recomputing the window.

ATM and BC are rolled out in the real simulator for longer than their frame history (so the window
fills and slides); at every step the incremental action is compared with `predict_actions` on the
whole window, rebuilt from the raw observations.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from anytraj import load_policy
from anytraj.envs import make

STEPS = 8  # > frame_history: the window fills, then slides
# Largest |incremental - full| allowed per action component (env units, actions in [-1, 1]). Measured
# here: exactly 0 in both precisions (each frame goes through the same operations either way); a
# kernel that blocks a batch of one frame differently from a batch of T may round differently, by
# ~1e-7 in fp32 and up to ~1e-2 in bf16 (8 mantissa bits).
TOLERANCE = {"fp32": 1e-5, "bf16": 1e-2}


@pytest.fixture(scope="module")
def policies(tiny_policies):
    return tiny_policies


def _full_window_action(policy, window: list[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> np.ndarray:
    """The newest action from `predict_actions` over the whole window of (images, proprio, tracks)."""
    images, proprio, tracks = (np.stack(parts) for parts in zip(*window, strict=True))
    batch = {
        "images": torch.from_numpy(images)[None],  # (1, T, V, 3, H, W)
        "proprio": torch.from_numpy(proprio)[None],  # (1, T, P)
        "tracks": torch.from_numpy(tracks)[None],  # (1, T, V, K, H_track, 2)
        "text_emb": torch.from_numpy(policy._text)[None],  # (1, D_text)
    }
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=policy.precision == "bf16"):
        actions = policy.predict_actions(batch)  # (1, T, A)
    return np.clip(policy.action_norm.unnormalize(actions[0, -1].float().numpy()), -1.0, 1.0)


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
@pytest.mark.parametrize("kind", ["atm", "bc"])
def test_incremental_actions_equal_full_recomputation(policies, kind, precision):
    policy = load_policy(policies[kind])
    policy.precision = precision
    history = policy.config.frame_history
    env = make("metaworld", "reach", image_size=64)
    policy.reset(env.instruction)
    obs, _ = env.reset(seed=3)
    window, worst = [], 0.0
    for _ in range(STEPS):
        action = policy.select_action(obs)
        images = np.stack([obs[f"{v}_rgb"] for v in policy.views]).astype(np.float32) / 255.0
        tracks = policy.last_tracks if kind == "atm" else np.zeros_like(policy._frame_tracks(obs))
        window = [*window, (images.transpose(0, 3, 1, 2), policy.proprio(obs), tracks)][-history:]
        worst = max(worst, float(np.abs(action - _full_window_action(policy, window)).max()))
        obs, *_ = env.step(action)
    assert worst <= TOLERANCE[precision], f"{kind} {precision}: incremental differs from full by {worst:.2e}"


def test_a_new_episode_starts_from_an_empty_window(policies):
    """reset() drops the cached encodings: the first action of an episode does not see the last one's frames."""
    env = make("metaworld", "reach", image_size=64)
    policy = load_policy(policies["atm"])
    policy.reset(env.instruction)
    first, _ = env.reset(seed=5)
    a0 = policy.select_action(first)
    obs = first
    for _ in range(4):
        obs, *_ = env.step(policy.select_action(obs))
    policy.reset(env.instruction)
    np.testing.assert_array_equal(policy.select_action(first), a0)


def test_the_text_encoder_loads_once_per_policy(policies):
    policy = load_policy(policies["bc"])
    policy.reset("reach the goal")
    encoder = policy.runtime["text_encoder"]
    for _ in range(3):
        policy.reset("reach the goal")
    policy.reset("open the door")
    assert policy.runtime["text_encoder"] is encoder
    assert encoder.num_computed == 2  # one per distinct instruction, whatever the number of episodes
