"""Meta-World env (built through the factory): determinism, upright cameras, state restore, geometry."""

from __future__ import annotations

import numpy as np
import pytest

from anytraj.data.format import Dataset
from anytraj.envs import env_from_episode, env_spec, make, resolve_tasks
from anytraj.envs.camera import project, unproject


def _env(task: str, **kwargs):
    return make("metaworld", task, **kwargs)


def _rollout(task: str, seed: int, steps: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
    env = _env(task, image_size=64)
    obs, _ = env.reset(seed=seed)
    frames, actions = [], []
    for _ in range(steps):
        frames.append(obs["agentview_rgb"])
        actions.append(env.expert_action())
        obs, _, _, _, _ = env.step(actions[-1])
    env.close()
    return frames, actions


def test_same_seed_same_frames_and_expert_actions():
    frames_a, actions_a = _rollout("push", seed=7, steps=8)
    frames_b, actions_b = _rollout("push", seed=7, steps=8)
    for a, b in zip(frames_a, frames_b, strict=True):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(np.stack(actions_a), np.stack(actions_b))


def test_different_seeds_move_objects():
    env = _env("push", image_size=64)
    first = env.reset(seed=1)[0]["mw_state"][4:7].copy()  # object position
    second = env.reset(seed=2)[0]["mw_state"][4:7]
    assert np.linalg.norm(first - second) > 1e-3


def test_observation_keys_shapes_and_dtypes():
    env = _env("reach", image_size=(48, 64))
    obs, _ = env.reset(seed=0)
    assert obs["agentview_rgb"].shape == (48, 64, 3) and obs["agentview_rgb"].dtype == np.uint8
    assert obs["eye_in_hand_rgb"].shape == (48, 64, 3)
    assert obs["ee_pos"].shape == (3,) and obs["ee_pos"].dtype == np.float32
    assert obs["gripper_states"].shape == (1,)
    obs, reward, terminated, truncated, info = env.step(np.zeros(4, dtype=np.float32))
    assert isinstance(info["success"], bool) and isinstance(reward, float) and not terminated and not truncated
    assert env.observation_space.contains(obs)


def test_episode_is_truncated_exactly_at_max_steps_and_never_terminates():
    env = _env("reach", image_size=32, max_steps=5)
    env.reset(seed=0)
    ends = [env.step(np.zeros(4, dtype=np.float32))[2:4] for _ in range(5)]
    assert ends == [(False, False)] * 4 + [(False, True)]


def test_bad_action_is_rejected_with_its_shape():
    env = _env("reach", image_size=32)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"shape \(4,\)"):
        env.step(np.zeros(3))
    with pytest.raises(ValueError, match="NaN"):
        env.step(np.array([0, np.nan, 0, 0]))


def test_agentview_is_upright_and_projection_matches_rendered_geometry():
    env = _env("reach", image_size=128)
    env.reset(seed=0)
    K, pose = env.camera_intrinsics("agentview"), env.camera_extrinsics("agentview")
    (_, v_table), (_, v_above) = project(np.array([[0, 0.6, 0.0], [0, 0.6, 0.5]]), K, pose)[0]
    assert v_above < v_table, "a point above the table must appear higher in an upright image"
    # Pixel -> 3-D (rendered depth) -> pixel is exact, and the 3-D point lies on the surface.
    depth = env.render_depth("agentview")
    ys, xs = np.mgrid[8:120:16, 8:120:16]
    uv = np.stack([xs.ravel() + 0.5, ys.ravel() + 0.5], axis=1)
    z = depth[ys.ravel(), xs.ravel()]
    world = unproject(uv, z, K, pose)
    uv_back, z_back = project(world, K, pose)
    np.testing.assert_allclose(uv_back, uv, atol=1e-9)
    np.testing.assert_allclose(z_back, z, rtol=1e-9)


def test_tcp_projects_onto_gripper_pixels():
    env = _env("reach", image_size=128)
    obs, _ = env.reset(seed=3)
    uv, _ = project(
        obs["ee_pos"][None].astype(np.float64), env.camera_intrinsics("agentview"), env.camera_extrinsics("agentview")
    )
    seg = env.render_segmentation("agentview")
    x, y = np.floor(uv[0]).astype(int)
    window = seg[max(y - 3, 0) : y + 4, max(x - 3, 0) : x + 4]
    names = {env.model.body(int(b)).name for b in np.unique(window) if b >= 0}
    assert names & {"rightpad", "leftpad", "rightclaw_it", "leftclaw_it", "hand", "right_hand"}, names


def test_every_mt50_task_has_an_instruction_and_suites_resolve():
    spec = env_spec("metaworld")
    mt50 = spec.suites["mt50"]
    assert len(mt50) == 50 and all(spec.instructions[t] for t in mt50)
    assert [spec.task_index(t) for t in mt50] == list(range(50))
    assert len(spec.suites["mw10"]) == 10 and set(spec.suites["mw3"]) <= set(mt50)
    assert resolve_tasks("mw3", "push,reach-v3") == ["push", "reach"]
    assert resolve_tasks("mw3") == ["reach", "drawer-close", "button-press-topdown"]
    with pytest.raises(ValueError, match="unknown Meta-World task"):
        resolve_tasks(None, "push,fly")
    with pytest.raises(ValueError, match="unknown suite"):
        resolve_tasks("mw7")


def test_restored_state_rerenders_stored_frames_pixel_for_pixel(tiny_dataset):
    with Dataset(tiny_dataset) as ds:
        for name in ds.demo_names[:2]:
            episode = ds.episode(name)
            env = env_from_episode(episode)
            for t in range(0, episode.length, 7):
                env.set_state(episode.states[t])
                for view in env.views:
                    np.testing.assert_array_equal(
                        env.render(view), episode.obs[f"{view}_rgb"][t], err_msg=f"{name} {view} frame {t}"
                    )
                    np.testing.assert_allclose(
                        env.camera_extrinsics(view), episode.sim[f"{view}/extrinsics"][t], atol=1e-12
                    )
            env.close()
