"""robosuite behind the env factory: spaces, determinism, the scripted experts on every arm, a
collected dataset that re-renders pixel for pixel, and the sim tracker against an independent
projection of body points."""

from __future__ import annotations

import warnings

import mujoco
import numpy as np
import pytest
from gymnasium import spaces
from gymnasium.utils.env_checker import check_env

from anytraj.data.format import Dataset
from anytraj.data.tracks_sidecar import TrackSidecar
from anytraj.envs import env_from_episode, env_spec, make, resolve_tasks
from anytraj.envs.collect import CollectConfig, collect, episode_seed
from anytraj.envs.robosuite.tasks import ROBOTS, TASK_IDS
from anytraj.tracking.annotate import AnnotateConfig, annotate
from anytraj.tracking.base import TrackContext
from anytraj.tracking.registry import make_tracker
from anytraj.tracking.sampling import SamplingConfig

ENV = "robosuite"


def _seed(task: str, episode: int = 0) -> int:
    return episode_seed(0, task, episode, env_name=ENV)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> str:
    """2 expert episodes of Lift-Panda at 64 px, collected like any Meta-World dataset."""
    out = tmp_path_factory.mktemp("robosuite") / "lift.h5"
    cfg = CollectConfig(tasks=["Lift-Panda"], episodes_per_task=2, labeled_per_task=1, image_size=64, env_name=ENV)
    collect(out, cfg, workers=1, progress=False)
    return str(out)


def test_registered_tasks_suites_and_spaces():
    spec = env_spec(ENV)
    assert set(spec.suites["all"]) == set(spec.instructions) and len(spec.instructions) == 3 * (len(ROBOTS) + 1)
    assert spec.suites["gripperonly"] == ("Lift-GripperOnly", "Stack-GripperOnly", "PickPlaceCan-GripperOnly")
    assert resolve_tasks("lift", env_name=ENV) == ["Lift-Panda", "Lift-UR5e", "Lift-IIWA"]
    assert resolve_tasks(None, "lift-panda,PickPlaceCan-UR5e", env_name=ENV) == ["Lift-Panda", "PickPlaceCan-UR5e"]
    assert [spec.task_index(t) for t in spec.suites["all"]] == list(range(len(spec.instructions)))
    with pytest.raises(ValueError, match="unknown robosuite task"):
        resolve_tasks(None, "Lift-Sawyer", env_name=ENV)

    env = make(ENV, "Stack-UR5e", image_size=(48, 64))
    assert (env.instruction, env.action_dim) == ("stack the red cube on the green cube", 7)
    assert env.action_space == spaces.Box(-1.0, 1.0, (7,), dtype=np.float32)
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs) and info["seed"] == 0
    # The Meta-World env's keys and widths: 8 proprio dims (joints zero-padded for the 6-joint UR5e).
    assert obs["agentview_rgb"].shape == obs["eye_in_hand_rgb"].shape == (48, 64, 3)
    assert obs["joint_states"].shape == (7,) and obs["joint_states"][6] == 0.0
    assert obs["gripper_states"].shape == (1,) and obs["ee_pos"].shape == (3,)
    assert obs["object_state"].shape == (14,) and obs["joint_states"].dtype == np.float32
    obs, reward, terminated, truncated, info = env.step(np.zeros(7, dtype=np.float32))
    assert env.observation_space.contains(obs) and isinstance(reward, float) and isinstance(info["success"], bool)
    assert not terminated and not truncated
    with pytest.raises(ValueError, match=r"shape \(7,\)"):
        env.step(np.zeros(4))
    assert env.env_args() == {"env_name": ENV, "type": ENV, "env_kwargs": {"image_size": [48, 64], "views": {
        "agentview": "agentview", "eye_in_hand": "robot0_eye_in_hand"}, "max_steps": 500}}  # fmt: skip
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    expected = ("infinity", "not having a spec")  # unbounded proprio Boxes, no gymnasium EnvSpec: as Meta-World
    assert not [str(w.message) for w in caught if not any(e in str(w.message) for e in expected)]
    env.close()


@pytest.mark.e2e
def test_same_seed_same_frames_and_actions_in_a_fresh_env():
    def rollout(env, seed: int) -> tuple[np.ndarray, np.ndarray]:
        obs, _ = env.reset(seed=seed)
        frames, actions = [], []
        for _ in range(6):
            frames.append(np.concatenate([obs["agentview_rgb"], obs["eye_in_hand_rgb"]], axis=1))
            actions.append(env.expert_action())
            obs, *_ = env.step(actions[-1])
        return np.stack(frames), np.stack(actions)

    first = make(ENV, "Lift-UR5e", image_size=48)
    frames_a, actions_a = rollout(first, 11)
    cube_a = first.object_pose(0)[0]
    rollout(first, 12)
    assert np.linalg.norm(first.object_pose(0)[0] - cube_a) > 1e-3, "another seed must move the cube"
    first.close()
    again = make(ENV, "Lift-UR5e", image_size=48)
    frames_b, actions_b = rollout(again, 11)
    again.close()
    np.testing.assert_array_equal(frames_a, frames_b)
    np.testing.assert_array_equal(actions_a, actions_b)


@pytest.mark.e2e
@pytest.mark.parametrize(
    "task, episodes",
    [*[(f"Lift-{robot}", 2) for robot in ROBOTS], ("Stack-IIWA", 1), ("PickPlaceCan-UR5e", 1)],
)
def test_expert_succeeds(task, episodes):
    env = make(ENV, task, image_size=32, views={})  # no cameras: the expert reads the simulator
    for episode in range(episodes):
        env.reset(seed=_seed(task, episode))
        for _ in range(250):
            _, _, _, _, info = env.step(env.expert_action())
            if info["success"]:
                break
        assert info["success"], f"{task} expert failed from seed {_seed(task, episode)}"
    env.close()


@pytest.mark.e2e
def test_collected_dataset_rerenders_pixel_for_pixel(dataset):
    with Dataset(dataset) as ds:
        assert len(ds) == 2 and ds.mask("labeled") == ["demo_0"]
        assert set(ds.views()) == {"agentview", "eye_in_hand"}
        episode = ds.episode("demo_0")
    assert episode.success and episode.actions.shape == (episode.length, 7)
    assert episode.sim["eye_in_hand/extrinsics"].shape == (episode.length, 4, 4)
    env = env_from_episode(episode)
    for t in sorted({0, episode.length // 2, episode.length - 1}):
        env.set_state(episode.states[t])
        for view in ("agentview", "eye_in_hand"):
            np.testing.assert_array_equal(env.render(view), episode.obs[f"{view}_rgb"][t], err_msg=f"{view} t={t}")
            np.testing.assert_allclose(env.camera_extrinsics(view), episode.sim[f"{view}/extrinsics"][t], atol=1e-12)
    env.close()


def _pinhole(point: np.ndarray, K: np.ndarray, camera_to_world: np.ndarray) -> np.ndarray:
    """World point -> pixel (x, y), written out: OpenCV camera axes, x right, y down, z forward."""
    cam = camera_to_world[:3, :3].T @ (point - camera_to_world[:3, 3])
    return np.array([K[0, 0] * cam[0] / cam[2] + K[0, 2], K[1, 1] * cam[1] / cam[2] + K[1, 2]])


def test_sim_tracker_agrees_with_ray_casts_and_body_poses(dataset):
    """Query every pixel that shows the cube at frame 0. Lift each with mujoco.mj_ray through the
    stored camera (exact, no rendered depth), move that body point with MuJoCo's body pose at every
    frame, project it with the stored intrinsics and per-frame extrinsics: <= 1e-3 px from `sim`."""
    with Dataset(dataset) as ds:
        episode = ds.episode("demo_0")
    T, H, W = episode.obs["agentview_rgb"].shape[:3]
    tracker = make_tracker("sim")
    geomgroup = np.array([0, 1, 1, 0, 0, 0], dtype=np.uint8)  # what the env renders: robosuite's group 0 hidden
    for view in ("agentview", "eye_in_hand"):
        K, extrinsics = episode.sim[f"{view}/intrinsics"], episode.sim[f"{view}/extrinsics"]
        context = TrackContext(view=view, episode=episode, source=f"lift demo_0 {view}")
        env = tracker._scene_for(context)
        model, data = env.model, env.data
        cube, cam = model.body("cube_main").id, model.camera(env.camera_names[view]).id
        env.set_state(episode.states[0])
        ys, xs = np.nonzero(env.render_segmentation(view) == cube)
        assert len(xs) >= 2, f"{view}: the cube shows at frame 0"
        pixels = np.stack([xs, ys], axis=1) + 0.5  # (N, 2) pixel centres
        anchors = []
        for u, v in pixels:
            origin = extrinsics[0][:3, 3]
            direction = extrinsics[0][:3, :3] @ np.array([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], 1.0])
            geom = np.array([-1], dtype=np.int32)
            dist = mujoco.mj_ray(model, data, origin, direction, geomgroup, 1, -1, geom)
            assert geom[0] >= 0 and model.geom_bodyid[geom[0]] == cube, f"{view}: ray through ({u}, {v}) hits the cube"
            anchors.append(data.xmat[cube].reshape(3, 3).T @ (origin + dist * direction - data.xpos[cube]))
        tracks, vis = tracker.track(episode.obs[f"{view}_rgb"], np.concatenate([np.zeros((len(pixels), 1)),
                                    pixels / [W, H]], axis=1), context)  # fmt: skip
        errors, moved = [], []
        for t in range(T):
            env.set_state(episode.states[t])
            # The stored extrinsics are MuJoCo's camera pose (y and z flipped to OpenCV's axes).
            np.testing.assert_allclose(extrinsics[t][:3, :3], data.cam_xmat[cam].reshape(3, 3) @ np.diag([1, -1, -1]),
                                       atol=1e-9)  # fmt: skip
            rotation, position = data.xmat[cube].reshape(3, 3), data.xpos[cube]
            expected = np.stack([_pinhole(rotation @ a + position, K, extrinsics[t]) for a in anchors])  # (N, 2)
            errors += list(np.abs(expected - tracks[t] * [W, H]).max(axis=1)[vis[t]])
            moved.append(expected[:, 1].mean())
        assert vis[0].all() and len(errors) >= T, f"{view}: the cube stays visible most of the time"
        assert max(errors) <= 1e-3, f"{view}: max {max(errors):.2e} px"  # both ray-cast: equal up to round-off
        if view == "agentview":  # the cube is lifted: it moves up the upright image
            assert moved[0] - moved[-1] > 3.0


def test_sim_tracker_annotates_the_collected_dataset(dataset):
    sidecar = annotate(dataset, AnnotateConfig(sampling=SamplingConfig(grid_size=6, num_points=24)), progress=False)
    with Dataset(dataset) as ds, TrackSidecar(sidecar, ds) as tracks:
        for demo in ds.demo_names:
            for view in ("agentview", "eye_in_hand"):
                points, vis = tracks.tracks(demo, view)
                assert points.shape == (ds.length(demo), 24, 2) and vis.shape == points.shape[:2]
                assert np.isfinite(points).all() and vis.any()


@pytest.mark.e2e
def test_gripper_only_moves_as_the_panda_and_draws_only_its_gripper():
    """ "Lift-GripperOnly" is the Panda's physics and expert, drawn without arm, base or mount: the same
    states as Lift-Panda under the same actions, and no pixel (RGB or segmentation) of the arm."""
    assert TASK_IDS[-3:] == ("Lift-GripperOnly", "Stack-GripperOnly", "PickPlaceCan-GripperOnly")  # appended
    drawn, panda = make(ENV, "Lift-GripperOnly"), make(ENV, "Lift-Panda")
    drawn.reset(seed=5)
    panda.reset(seed=5)
    for _ in range(10):
        action = panda.expert_action()
        obs, *_ = drawn.step(action)
        reference, *_ = panda.step(action)
    np.testing.assert_array_equal(drawn.get_state(), panda.get_state())
    for view in ("agentview", "eye_in_hand"):
        seg = drawn.render_segmentation(view)
        names = {drawn.model.body(int(b)).name for b in np.unique(seg[seg >= 0])}
        assert not any(n.startswith(("robot0_", "mount0_")) for n in names), f"{view}: {sorted(names)}"
        assert any(n.startswith("gripper0_") for n in names), f"{view}: the gripper is drawn"
    arm = np.isin(panda.render_segmentation("agentview"),
                  [b for b in range(panda.model.nbody) if panda.model.body(b).name.startswith("robot0_")])  # fmt: skip
    assert arm.any() and not np.array_equal(obs["agentview_rgb"][arm], reference["agentview_rgb"][arm])
    drawn.close()
    panda.close()
