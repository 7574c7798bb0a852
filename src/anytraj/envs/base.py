"""The interface every simulator of anytraj implements: a `gymnasium.Env` plus what the
pipeline needs on top (instruction, scripted expert, cameras, full state, scene rebuild).

Collection, tracking and evaluation reach a simulator only through `anytraj.envs.make` and
these two classes, never through the simulator's own package.

Observations are a flat dict, keyed as in the dataset format:
  "<view>_rgb"      (H, W, 3) uint8, upright
  "<proprio key>"   (D,) float32, e.g. "ee_pos" (3,), "gripper_states" (1,)
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

Obs = dict[str, np.ndarray]


def observation_space_for(views: tuple[str, ...], height: int, width: int, low_dim: dict[str, int]) -> spaces.Dict:
    """The Dict space of a flat observation: `<view>_rgb` uint8 (H, W, 3) images and
    unbounded float32 (D,) vectors."""
    entries: dict[str, spaces.Space] = {
        f"{view}_rgb": spaces.Box(0, 255, (height, width, 3), dtype=np.uint8) for view in views
    }
    for key, dim in low_dim.items():
        entries[key] = spaces.Box(-np.inf, np.inf, (dim,), dtype=np.float32)
    return spaces.Dict(entries)


class RobotEnv(gymnasium.Env, ABC):
    """A goal-directed manipulation task with camera views and a success signal.

    Subclasses set the attributes below and both spaces in `__init__`."""

    env_name: str  # the simulator's registered name, e.g. "metaworld"
    task: str  # the task's name, e.g. "drawer-open"
    instruction: str  # what a person would tell the robot, e.g. "open the drawer"
    views: tuple[str, ...]  # image views in every observation, e.g. ("agentview", "eye_in_hand")
    action_dim: int
    max_steps: int  # the benchmark's episode horizon: `step` truncates there
    action_space: spaces.Box  # (action_dim,) float32, in the env's own range
    observation_space: spaces.Dict  # one entry per observation key (see `observation_space_for`)

    @abstractmethod
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Obs, dict[str, Any]]:
        """Start a new episode; the same seed gives the same scene and the same first frame.
        Returns (obs, info). Implementations call `super().reset(seed=seed)` first: it seeds
        `self.np_random`, from which `seed=None` draws."""
        super().reset(seed=seed, options=options)

    @abstractmethod
    def step(self, action: np.ndarray) -> tuple[Obs, float, bool, bool, dict[str, Any]]:
        """Apply one action (A,) float32. Returns (obs, reward, terminated, truncated, info),
        with info["success"] a bool."""

    def expert_action(self) -> np.ndarray:
        """A scripted expert's action (A,) float32 for the current state."""
        raise NotImplementedError(
            f"{self.env_name} env {type(self).__name__} has no scripted expert: "
            "collect demonstrations another way or import them (anytraj import-videos)"
        )

    @abstractmethod
    def env_args(self) -> dict[str, Any]:
        """What a dataset stores to rebuild this env: {"env_name", "type", "env_kwargs"}, such that
        `make(env_args["env_name"], task, **env_args["env_kwargs"])` makes an equivalent env."""

    def close(self) -> None:
        """Release renderers and simulator resources (safe to call twice)."""


class SimulatorStateEnv(RobotEnv):
    """A simulated env whose full state can be saved and restored (needed for exact tracking)."""

    height: int  # every view's image size, pixels
    width: int

    @abstractmethod
    def get_state(self) -> np.ndarray:
        """The full simulator state (S,) float64 of the current frame."""

    @abstractmethod
    def set_state(self, state: np.ndarray) -> None:
        """Restore a state from `get_state` (kinematics recomputed, nothing integrated)."""

    @abstractmethod
    def render(self, view: str | None = None) -> np.ndarray:
        """RGB (H, W, 3) uint8 of the current state, upright, exactly as in observations;
        `view=None` (gymnasium's `render()`) renders the first view."""

    @abstractmethod
    def render_depth(self, view: str) -> np.ndarray:
        """(H, W) float32 depth along the optical axis, metres."""

    @abstractmethod
    def render_segmentation(self, view: str) -> np.ndarray:
        """(H, W) int32 id of the body each pixel shows; -1 where nothing is."""

    @abstractmethod
    def camera_intrinsics(self, view: str) -> np.ndarray:
        """(3, 3) pinhole matrix K in pixels of the upright image (OpenCV convention)."""

    @abstractmethod
    def camera_extrinsics(self, view: str) -> np.ndarray:
        """(4, 4) camera-to-world pose of the current frame, OpenCV axes (x right, y down, z forward)."""

    @abstractmethod
    def body_poses(self) -> tuple[np.ndarray, np.ndarray]:
        """World positions (nbody, 3) and rotation matrices (nbody, 3, 3) of every body."""

    @abstractmethod
    def scene(self) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """What rebuilds this episode's scene: arrays (stored under sim/scene/) and attrs (sim/
        attrs; must hold "simulator" = `env_name`, "state_spec_name" and "cameras")."""

    @abstractmethod
    def restore_scene(self, arrays: dict[str, np.ndarray]) -> None:
        """Put back the scene arrays of a stored episode (see `scene`)."""

    def load_episode(self, episode: Any) -> None:
        """Put this env (of the episode's task) into a stored episode's scene: its seeded reset,
        then its stored scene arrays; ready for `set_state(episode.states[t])`."""
        self.reset(seed=int(episode.seed))
        self.restore_scene(
            {key.removeprefix("scene/"): v for key, v in episode.sim.items() if key.startswith("scene/")}
        )

    @classmethod
    def stored_views(cls, episode: Any) -> tuple[dict[str, str], tuple[int, int]]:
        """The views (view -> camera name) and image size (height, width) a stored episode was
        recorded with, after checking that this simulator recorded it with its states."""
        attrs = episode.sim_attrs
        if attrs.get("simulator") != cls.env_name:
            raise ValueError(f"episode was recorded in simulator {attrs.get('simulator')!r}, not {cls.env_name}")
        if episode.states is None:
            raise ValueError(
                f"episode of task {episode.task!r} has no stored simulator states; it cannot be re-rendered: "
                "collect it with `anytraj collect`"
            )
        cameras = dict(item.split("=", 1) for item in str(attrs["cameras"]).split(","))
        height, width = next(episode.obs[f"{v}_rgb"] for v in cameras if f"{v}_rgb" in episode.obs).shape[1:3]
        return cameras, (height, width)

    @classmethod
    @abstractmethod
    def from_episode(cls, episode: Any) -> SimulatorStateEnv:
        """A new env in the scene of a stored episode (a `data.format.Episode` with states and sim/)."""
