"""The env factory: Meta-World through `make`, gymnasium's API, seeds, errors, and a toy
simulator that becomes usable everywhere by one registration."""

from __future__ import annotations

import warnings
from typing import Any

import gymnasium
import mujoco
import numpy as np
import pytest
from gymnasium import spaces
from gymnasium.utils.env_checker import check_env

from anytraj.data.format import Dataset
from anytraj.envs import (
    DEFAULT_ENV,
    EnvSpec,
    SimulatorStateEnv,
    available_envs,
    env_from_episode,
    env_name_of,
    env_spec,
    factory,
    make,
    register_env,
    resolve_tasks,
)
from anytraj.envs.base import observation_space_for
from anytraj.envs.collect import CollectConfig, collect, episode_seed
from anytraj.envs.mujoco_views import STATE_SPEC_NAME, MujocoViews


def test_metaworld_is_the_registered_default():
    assert DEFAULT_ENV == "metaworld" and "metaworld" in available_envs()
    spec = env_spec("metaworld")
    assert spec.default_suite in spec.suites and len(spec.instructions) == 50


def test_make_returns_a_gymnasium_env_with_matching_spaces():
    env = make("metaworld", "reach", image_size=64)
    assert isinstance(env, gymnasium.Env) and isinstance(env, SimulatorStateEnv)
    assert (env.env_name, env.task, env.instruction) == ("metaworld", "reach", "reach the goal position")
    assert env.action_space == spaces.Box(-1.0, 1.0, (4,), dtype=np.float32) and env.action_dim == 4
    assert set(env.observation_space) == {"agentview_rgb", "eye_in_hand_rgb", "ee_pos", "gripper_states",
                                          "joint_states", "mw_state"}  # fmt: skip
    assert env.observation_space["agentview_rgb"] == spaces.Box(0, 255, (64, 64, 3), dtype=np.uint8)
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs) and info["seed"] == 0
    obs, reward, terminated, truncated, info = env.step(env.expert_action())
    assert env.observation_space.contains(obs)
    assert isinstance(reward, float) and terminated is False and truncated is False
    assert isinstance(info["success"], bool)
    assert env.render().shape == (64, 64, 3)  # gymnasium's render(): the first view
    assert env.env_args() == {
        "env_name": "metaworld",
        "type": "metaworld",
        "env_kwargs": {"image_size": 64, "views": {"agentview": "corner2", "eye_in_hand": "gripperPOV"},
                       "max_steps": 500},
    }  # fmt: skip
    env.close()
    env.close()  # closing twice is harmless


def test_metaworld_passes_gymnasium_env_checker():
    # The full checker, render included: spaces, reset seeding (same seed -> same obs, seed=None
    # draws from np_random), step determinism and types, render, close.
    env = make("metaworld", "reach", image_size=32)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    # Left over, legitimately: proprio vectors are unbounded Boxes, and an env made without
    # gymnasium.make has no EnvSpec to test other render modes from.
    expected = ("infinity", "not having a spec")
    unexpected = [str(w.message) for w in caught if not any(e in str(w.message) for e in expected)]
    assert not unexpected, unexpected


def test_same_seed_same_frames_and_seed_none_draws_from_np_random():
    env = make("metaworld", "push", image_size=32)
    first, _ = env.reset(seed=5)
    second, _ = env.reset(seed=5)
    for key in first:
        np.testing.assert_array_equal(first[key], second[key], err_msg=key)
    _, info_a = env.reset()  # seeded by the reset(seed=5) before
    env.reset(seed=5)
    _, info_b = env.reset()
    assert info_a["seed"] == info_b["seed"] != 5
    replay, _ = env.reset(seed=info_a["seed"])
    np.testing.assert_array_equal(replay["agentview_rgb"], env.reset(seed=info_b["seed"])[0]["agentview_rgb"])
    env.close()


def test_unknown_env_task_and_suite_errors_name_the_known_ones():
    with pytest.raises(ValueError, match=r"unknown env 'gazebo'; registered envs: .*metaworld"):
        make("gazebo", "reach")
    with pytest.raises(ValueError, match=r"unknown Meta-World task 'fly'.*such as assembly, basketball"):
        make("metaworld", "fly")
    with pytest.raises(ValueError, match=r"unknown Meta-World task\(s\) \['fly'\]"):
        resolve_tasks(None, "push,fly")
    with pytest.raises(ValueError, match=r"unknown suite 'mw7'.*'mt50', 'mw10', 'mw3'"):
        resolve_tasks("mw7")
    with pytest.raises(ValueError, match="give a suite"):
        resolve_tasks()
    with pytest.raises(ValueError, match="names a task twice"):
        resolve_tasks(tasks="push,push-v3")
    assert make("metaworld", "reach-v3", image_size=16).task == "reach"


def test_env_name_of_reads_env_args_and_defaults_to_metaworld():
    assert env_name_of({"env_name": "metaworld", "env_kwargs": {}}) == "metaworld"
    assert env_name_of({"problem_info": {"language_instruction": "open the drawer"}}) == DEFAULT_ENV


def test_episode_seeds_of_metaworld_are_unchanged():
    # Computed with the code before the factory existed (MT50.index): datasets stay bit-identical.
    assert episode_seed(0, "reach", 0) == 1318903908
    assert episode_seed(0, "drawer-close", 3, 1) == 210690360
    assert episode_seed(1, "push", 2, 0, stream=1) == 1250768268
    assert episode_seed(7, "window-close", 59, 19, env_name="metaworld") == 852149374


def test_env_from_episode_rerenders_a_collected_episode_pixel_exact(tiny_dataset):
    with Dataset(tiny_dataset) as ds:
        episode = ds.episode(ds.demo_names[-1])
    env = env_from_episode(episode)
    assert (env.env_name, env.task) == ("metaworld", episode.task)
    for t in (0, episode.length // 2, episode.length - 1):
        env.set_state(episode.states[t])
        for view in env.views:
            np.testing.assert_array_equal(env.render(view), episode.obs[f"{view}_rgb"][t], err_msg=f"{view} {t}")
    env.close()
    sim_attrs, states = episode.sim_attrs, episode.states
    episode.states = None
    with pytest.raises(ValueError, match="has no stored simulator states; it cannot be re-rendered"):
        env_from_episode(episode)
    episode.states, scene = states, episode.sim.pop("scene/body_pos")
    with pytest.raises(ValueError, match=r"has no stored scene \(sim/scene\)"):
        env_from_episode(episode)
    episode.sim["scene/body_pos"], episode.sim_attrs = scene, {**sim_attrs, "simulator": "libero"}
    with pytest.raises(ValueError, match="recorded in simulator 'libero', not metaworld"):
        type(env).from_episode(episode)
    episode.sim_attrs = {}
    with pytest.raises(ValueError, match="names no simulator"):
        env_from_episode(episode)
    episode.sim_attrs = {"simulator": "gazebo"}
    with pytest.raises(ValueError, match="unknown env 'gazebo'"):
        env_from_episode(episode)


# -- a new simulator is one class + one registration -----------------------------------------
SLIDER_XML = """
<mujoco>
  <worldbody>
    <camera name="top" pos="0 0 2" xyaxes="1 0 0 0 1 0" fovy="60"/>
    <geom type="plane" size="1 1 .1" rgba=".6 .6 .6 1"/>
    <body name="slider" pos="0 0 .1">
      <joint name="x" type="slide" axis="1 0 0"/>
      <geom type="box" size=".08 .08 .05" rgba=".8 .2 .2 1"/>
    </body>
  </worldbody>
</mujoco>
"""
GOALS = {"slide-left": -0.3, "slide-right": 0.3}


class SliderEnv(SimulatorStateEnv):
    """A box on a 1-D rail under a top-down camera; the task says which end to push it to."""

    env_name = "toy-slider"
    action_dim = 1
    proprio_keys = ("x",)
    views = ("top",)

    def __init__(self, task: str, image_size: int = 32, max_steps: int = 50) -> None:
        self.task, self.instruction, self.max_steps = task, f"push the box to the {task[6:]}", max_steps
        self.height = self.width = image_size
        self.model = mujoco.MjModel.from_xml_string(SLIDER_XML)
        self.data = mujoco.MjData(self.model)
        self._views = MujocoViews(self.model, self.data, {"top": "top"}, image_size, image_size)
        self.action_space = spaces.Box(-1.0, 1.0, (1,), dtype=np.float32)
        self.observation_space = observation_space_for(self.views, image_size, image_size, {"x": 1})

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self.data.qpos[0] = self.np_random.uniform(-0.1, 0.1)  # (1,) start position
        self._t = 0
        mujoco.mj_forward(self.model, self.data)
        return self._observe(), {}

    def step(self, action):
        self.data.qpos[0] += 0.05 * float(np.clip(action[0], -1, 1))  # kinematic: 5 cm per step at most
        mujoco.mj_forward(self.model, self.data)
        self._t += 1
        success = abs(self.data.qpos[0] - GOALS[self.task]) < 0.02
        return self._observe(), float(success), False, self._t >= self.max_steps, {"success": bool(success)}

    def expert_action(self) -> np.ndarray:
        return np.clip([(GOALS[self.task] - self.data.qpos[0]) / 0.05], -1, 1).astype(np.float32)

    def env_args(self) -> dict[str, Any]:
        return {"env_name": self.env_name, "type": self.env_name,
                "env_kwargs": {"image_size": self.height, "max_steps": self.max_steps}}  # fmt: skip

    def _observe(self) -> dict[str, np.ndarray]:
        return {"top_rgb": self.render("top"), "x": self.data.qpos[:1].astype(np.float32)}

    # Rendering, geometry and state come from the shared MuJoCo views.
    def render(self, view=None):
        return self._views.render(view or "top")

    def render_depth(self, view):
        return self._views.render_depth(view)

    def render_segmentation(self, view):
        return self._views.render_segmentation(view)

    def camera_intrinsics(self, view):
        return self._views.camera_intrinsics(view)

    def camera_extrinsics(self, view):
        return self._views.camera_extrinsics(view)

    def body_poses(self):
        return self._views.body_poses()

    def get_state(self):
        return self._views.get_state()

    def set_state(self, state):
        self._views.set_state(state)

    def scene(self):
        return {}, {"simulator": self.env_name, "state_spec_name": STATE_SPEC_NAME, "cameras": "top=top"}

    def restore_scene(self, arrays):
        pass  # nothing in the model is randomized

    @classmethod
    def from_episode(cls, episode):
        env = cls(episode.task, image_size=episode.obs["top_rgb"].shape[1])
        env.load_episode(episode)
        return env

    def close(self) -> None:
        self._views.close()


SLIDER_SPEC = EnvSpec(
    name="toy-slider",
    env_cls=SliderEnv,
    instructions={task: f"push the box to the {task[6:]}" for task in GOALS},
    suites={"both": tuple(GOALS)},
    task_index=list(GOALS).index,
    default_suite="both",
    description="a box on a rail (test only)",
)


@pytest.fixture
def slider_registered(monkeypatch):
    """The toy simulator registered for one test only (the registry is restored afterwards)."""
    monkeypatch.setattr(factory, "_REGISTRY", dict(factory._REGISTRY))
    register_env(SLIDER_SPEC)
    return SLIDER_SPEC


def test_a_registered_toy_simulator_works_with_make_and_resolve_tasks(slider_registered):
    assert "toy-slider" in available_envs()
    register_env(SLIDER_SPEC)  # the same spec again: a no-op
    with pytest.raises(ValueError, match="already registered"):
        register_env(EnvSpec("toy-slider", SliderEnv, {"slide-left": "left"}, {}, lambda t: 0))
    assert resolve_tasks("both", env_name="toy-slider") == ["slide-left", "slide-right"]
    with pytest.raises(ValueError, match=r"unknown toy-slider task 'reach'.*slide-left, slide-right"):
        make("toy-slider", "reach")
    env = make("toy-slider", "slide-right", image_size=16)
    assert isinstance(env, SliderEnv) and isinstance(env, gymnasium.Env)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # unbounded proprio, no EnvSpec: as for Meta-World
        check_env(env)
    assert episode_seed(0, "slide-right", 0, env_name="toy-slider") != episode_seed(0, "slide-left", 0, env_name="toy-slider")  # fmt: skip


def test_a_registered_toy_simulator_collects_and_rebuilds_its_episodes(slider_registered, tmp_path):
    cfg = CollectConfig(tasks=resolve_tasks("both", env_name="toy-slider"), episodes_per_task=2,
                        labeled_per_task=1, image_size=16, max_steps=20, env_name="toy-slider")  # fmt: skip
    collect(tmp_path / "slider.h5", cfg, workers=1, progress=False)
    with Dataset(tmp_path / "slider.h5") as ds:
        assert env_name_of(ds.env_args) == "toy-slider"
        assert ds.env_args["env_kwargs"] == {"image_size": 16, "max_steps": 20}
        episode = ds.episode(ds.demo_names[-1])
    assert episode.success and episode.task == "slide-right" and episode.instruction == "push the box to the right"
    env = env_from_episode(episode)
    assert isinstance(env, SliderEnv)
    for t in range(episode.length):
        env.set_state(episode.states[t])
        np.testing.assert_array_equal(env.render("top"), episode.obs["top_rgb"][t], err_msg=f"frame {t}")
