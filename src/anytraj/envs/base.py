"""The one small interface every simulator of anytraj implements.

Meta-World is the first; LIBERO and robosuite follow the same contract, so collection,
tracking and evaluation never look at a simulator directly.

Observations are a flat dict, keyed as in the dataset format:
  "<view>_rgb"      (H, W, 3) uint8, upright
  "<proprio key>"   (D,) float32, e.g. "ee_pos" (3,), "gripper_states" (1,)
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any

import numpy as np

Obs = dict[str, np.ndarray]


class RobotEnv(ABC):
    """A goal-directed manipulation task with camera views and a success signal."""

    task: str  # the task's name, e.g. "drawer-open"
    instruction: str  # what a person would tell the robot, e.g. "open the drawer"
    views: tuple[str, ...]  # image views in every observation, e.g. ("agentview", "eye_in_hand")
    proprio_keys: tuple[str, ...]  # low-dimensional observation keys
    action_dim: int
    max_steps: int  # the benchmark's episode horizon

    @abstractmethod
    def reset(self, seed: int) -> Obs:
        """Start a new episode; the same seed gives the same scene and the same first frame."""

    @abstractmethod
    def step(self, action: np.ndarray) -> tuple[Obs, float, bool, dict[str, Any]]:
        """Apply one action (A,) float32. Returns (obs, reward, done, info) with info["success"]."""

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release renderers and simulator resources."""


class SimulatorStateEnv(RobotEnv):
    """A simulated env whose full state can be saved and restored (needed for exact tracking)."""

    @abstractmethod
    def get_state(self) -> np.ndarray:
        """The full simulator state (S,) float64 of the current frame."""

    @abstractmethod
    def set_state(self, state: np.ndarray) -> None:
        """Restore a state from `get_state` (kinematics recomputed, nothing integrated)."""

    @abstractmethod
    def render(self, view: str) -> np.ndarray:
        """RGB (H, W, 3) uint8 of the current state, upright, exactly as in observations."""

    @abstractmethod
    def camera_intrinsics(self, view: str) -> np.ndarray:
        """(3, 3) pinhole matrix K in pixels of the upright image (OpenCV convention)."""

    @abstractmethod
    def camera_extrinsics(self, view: str) -> np.ndarray:
        """(4, 4) camera-to-world pose of the current frame, OpenCV axes (x right, y down, z forward)."""
