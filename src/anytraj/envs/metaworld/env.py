"""Meta-World as a gymnasium env behind anytraj's interface, rendered headless and fast.

Two upright views mirror LIBERO: the third-person `corner2` camera as `agentview` and the
wrist-mounted `gripperPOV` as `eye_in_hand`. Rendering uses our own `mujoco.Renderer` with
shadows, reflections and anti-aliasing off (about 10x faster than Meta-World's defaults here).
The `metaworld` package is imported only when an env is built (it is slow to import).
"""

from __future__ import annotations

import functools
import os
import warnings
from typing import Any, ClassVar

import mujoco
import numpy as np
from gymnasium import spaces

from anytraj.envs.base import Obs, observation_space_for
from anytraj.envs.metaworld.tasks import METAWORLD_VERSION_SUFFIX, instruction
from anytraj.envs.mujoco_views import STATE_SPEC, STATE_SPEC_NAME, MujocoViews, MujocoViewsEnv

ENV_NAME = "metaworld"  # the registered name, also stored in datasets (env_args, sim/ attrs)

DEFAULT_VIEWS: dict[str, str] = {"agentview": "corner2", "eye_in_hand": "gripperPOV"}

# Cameras whose image comes out upside-down from MuJoCo (world "up" projects downwards);
# measured on Meta-World 3.1.1 by projecting a point above the table. They are rotated by
# 180 degrees once, here, and their extrinsics describe the rotated camera.
ROTATE_180 = frozenset({"corner", "corner2", "corner3", "corner4"})


PROPRIO_KEYS = ("ee_pos", "gripper_states", "joint_states")
SAWYER_ARM_JOINTS = 7
MW_STATE_DIM = 39  # Meta-World's own observation vector, kept as obs["mw_state"]
LOW_DIM_OBS = {"ee_pos": 3, "gripper_states": 1, "joint_states": SAWYER_ARM_JOINTS, "mw_state": MW_STATE_DIM}


@functools.cache
def _metaworld_task(sim_name: str, variation: int) -> Any:
    """Meta-World's task `variation` of `sim_name` (an immutable Task: the name and pickled goal data). MT1 makes
    all 50 by resetting a scratch env 50 times (0.7 s; seeded, and it restores numpy's global random state), so
    it is made once per process instead of once per env."""
    import metaworld

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return metaworld.MT1(sim_name, seed=0).train_tasks[variation]


def _make_metaworld_env(sim_name: str, variation: int) -> Any:
    import metaworld

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = metaworld.env_dict.ALL_V3_ENVIRONMENTS[sim_name]()  # the class MT1 names
        env.set_task(_metaworld_task(sim_name, variation))
    return env


class MetaWorldEnv(MujocoViewsEnv):
    """One Meta-World task; every `reset(seed=...)` draws fresh, seeded object and goal positions.

    Episodes never terminate (Meta-World keeps running after success, `info["success"]` says
    when it is reached); they are truncated after `max_steps` steps.
    """

    env_name = ENV_NAME
    action_dim = 4
    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 80}  # Meta-World: dt = 12.5 ms
    render_mode = "rgb_array"

    def __init__(
        self,
        task: str,
        image_size: int | tuple[int, int] = 128,
        views: dict[str, str] | None = None,
        max_steps: int = 500,
        variation: int = 0,
    ) -> None:
        self.task = task
        self.sim_name = task + METAWORLD_VERSION_SUFFIX
        self.instruction = instruction(task)
        self.variation = variation
        self.height, self.width = (image_size, image_size) if isinstance(image_size, int) else tuple(image_size)
        self.camera_names = dict(views or DEFAULT_VIEWS)
        self.views = tuple(self.camera_names)
        self.max_steps = max_steps
        self.action_space = spaces.Box(-1.0, 1.0, (self.action_dim,), dtype=np.float32)
        self.observation_space = observation_space_for(self.views, self.height, self.width, LOW_DIM_OBS)

        self._env = _make_metaworld_env(self.sim_name, variation)
        self._env.max_path_length = max_steps
        self.model, self.data = self._env.model, self._env.data
        self._views = MujocoViews(self.model, self.data, self.camera_names, self.height, self.width, ROTATE_180)
        self._last_mw_obs: np.ndarray | None = None
        self.last_seed: int | None = None  # the seed of the current episode
        self._closed = False

    # -- episode -------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Obs, dict[str, Any]]:
        """A fresh scene from `seed`; with `seed=None`, the seed is drawn from `self.np_random`
        (itself seeded by the last given seed, gymnasium-style). `options` are not used.
        info["seed"] is the episode's seed: `reset(seed=info["seed"])` replays the episode."""
        super().reset(seed=seed)
        if seed is None:
            seed = int(self.np_random.integers(2**31 - 1))
        env = self._env
        # Meta-World ignores reset(seed=...): fresh positions need an unfrozen, seeded rand_vec.
        env._freeze_rand_vec = False
        env.seeded_rand_vec = True
        env.seed(int(seed))
        self.last_seed = int(seed)
        mw_obs, _ = env.reset()
        # reset_model moves goal sites after its last forward pass: recompute kinematics so the
        # first frame renders exactly as its stored state restores.
        mujoco.mj_forward(self.model, self.data)
        self._last_mw_obs = mw_obs
        return self._observe(mw_obs), {"seed": self.last_seed, "success": False}

    def step(self, action: np.ndarray) -> tuple[Obs, float, bool, bool, dict[str, Any]]:
        if self._last_mw_obs is None:
            raise RuntimeError(f"{self.task}: call reset(seed=...) before step()")
        action = self.checked_action(action)
        mw_obs, reward, _, truncated, info = self._env.step(action)
        self._last_mw_obs = mw_obs
        info = dict(info)
        info["success"] = bool(info["success"])
        return self._observe(mw_obs), float(reward), False, bool(truncated), info

    def expert_action(self) -> np.ndarray:
        """The scripted Meta-World expert's action (4,) for the current state."""
        from metaworld.policies import ENV_POLICY_MAP

        if not hasattr(self, "_expert"):
            self._expert = ENV_POLICY_MAP[self.sim_name]()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "Constant(s) may be too high": the env clips
            action = self._expert.get_action(self._last_mw_obs)
        return np.clip(np.asarray(action, dtype=np.float32), -1.0, 1.0)

    def _observe(self, mw_obs: np.ndarray) -> Obs:
        obs: Obs = {f"{view}_rgb": self.render(view) for view in self.views}
        obs["ee_pos"] = np.asarray(self._env.tcp_center, dtype=np.float32)  # (3,)
        obs["gripper_states"] = np.asarray(mw_obs[3:4], dtype=np.float32)  # (1,) opening in [0, 1]
        obs["joint_states"] = self.data.qpos[:SAWYER_ARM_JOINTS].astype(np.float32)  # (7,)
        obs["mw_state"] = np.asarray(mw_obs, dtype=np.float32)  # (39,) Meta-World's own vector
        return obs

    def env_args(self) -> dict[str, Any]:
        image_size = self.height if self.height == self.width else [self.height, self.width]
        return {
            "env_name": self.env_name,
            "type": self.env_name,
            "env_kwargs": {"image_size": image_size, "views": dict(self.camera_names), "max_steps": self.max_steps},
        }

    def scene(self) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """What rebuilds this episode's scene: the model fields that `reset` randomizes
        (object and goal placements) plus the names and versions that make the model."""
        import metaworld

        arrays = {
            "rand_vec": np.asarray(self._env._last_rand_vec, dtype=np.float64),
            "body_pos": self.model.body_pos.copy(),  # (nbody, 3)
            "body_quat": self.model.body_quat.copy(),  # (nbody, 4)
            "site_pos": self.model.site_pos.copy(),  # (nsite, 3)
        }
        attrs = {
            "simulator": self.env_name,
            "env_name": self.sim_name,
            "task_variation": self.variation,
            "model_file": os.path.relpath(self._env.model_name, os.path.dirname(metaworld.__file__)),
            "metaworld_version": _version("metaworld"),
            "mujoco_version": mujoco.__version__,
            "state_spec": STATE_SPEC,
            "state_spec_name": STATE_SPEC_NAME,
            "cameras": ",".join(f"{v}={c}" for v, c in self.camera_names.items()),
        }
        return arrays, attrs

    def restore_scene(self, arrays: dict[str, np.ndarray]) -> None:
        """Put back the randomized model fields of a stored episode (see `scene`)."""
        for key in ("body_pos", "body_quat", "site_pos"):
            target = getattr(self.model, key)
            if target.shape != arrays[key].shape:
                raise ValueError(f"stored sim/{key} has shape {arrays[key].shape}, this model has {target.shape}")
            target[:] = arrays[key]
        self._env._last_rand_vec = np.asarray(arrays["rand_vec"])
        self._last_mw_obs = None

    @classmethod
    def from_episode(cls, episode: Any) -> MetaWorldEnv:
        """Rebuild the scene of a stored episode (a `data.format.Episode` with states and sim/),
        ready for `set_state(episode.states[t])`."""
        cameras, (height, width) = cls.stored_views(episode)
        attrs = episode.sim_attrs
        if "scene/body_pos" not in episode.sim:
            raise ValueError(
                f"episode of task {episode.task!r} has no stored scene (sim/scene); "
                "it cannot be re-rendered: collect it with `anytraj collect`"
            )
        if int(attrs.get("state_spec", STATE_SPEC)) != STATE_SPEC:
            raise ValueError(f"stored state spec {attrs.get('state_spec')} differs from this version's {STATE_SPEC}")
        env = cls(
            episode.task,
            image_size=(height, width),
            views=cameras,
            variation=int(attrs.get("task_variation", 0)),
        )
        env.load_episode(episode)
        return env

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._views.close()
            self._env.close()


def _version(package: str) -> str:
    from importlib.metadata import version

    return version(package)
