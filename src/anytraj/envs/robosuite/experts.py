"""Scripted waypoint experts for the robosuite tasks, through the OSC_POSE controller.

robosuite ships no scripted policies. These read the simulator (gripper site pose, object poses)
and steer the gripper site through waypoints with a proportional controller on the 7-D delta
action: above the object with the fingers open and turned to the object's faces, down to it,
close, lift, and for Stack / PickPlaceCan carry over the goal, lower, open and retreat. A grasp
that is lost (the object no longer moves with the hand) starts the plan again. The same code
drives every arm: the target orientation is "fingers pointing down", whatever the arm.

`env.expert_action()` builds the task's expert at the first call of an episode (`reset` drops
it), so an expert's phase never outlives its episode. Measured success rates: docs/simulators/robosuite.md, "Scripted
experts".
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import mujoco
import numpy as np

if TYPE_CHECKING:
    from anytraj.envs.robosuite.env import RobosuiteEnv

# OSC_POSE scales actions in [-1, 1] to these deltas per step (robosuite's default controller config).
MAX_DPOS = 0.05  # m
MAX_DROT = 0.5  # rad

# The gripper site pointing down with yaw 0, as every arm here starts (x -> world y, z -> world -z).
R_DOWN = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])

OPEN, CLOSE = -1.0, 1.0


@dataclass(frozen=True)
class Plan:
    """What a task's expert does, in metres (world frame, z up)."""

    above: float = 0.08  # approach this high over the object's centre
    grasp_dz: float = 0.0  # the gripper site's height over the object's centre when closing
    lift: float = 0.12  # lift the object's centre this high over where it rested
    symmetric_yaw: float = np.pi / 2  # the object looks the same turned by this (cube: 90 deg); 0 = round
    place: bool = False  # carry it over a goal, lower and release (else: hold it up)
    release_dz: float = 0.015  # release when the object's bottom is this high over the goal surface


PLANS: dict[str, Plan] = {
    "Lift": Plan(lift=0.10),
    "Stack": Plan(lift=0.10, place=True),
    "PickPlaceCan": Plan(above=0.10, grasp_dz=0.0, lift=0.15, symmetric_yaw=0.0, place=True, release_dz=0.03),
}

CLOSE_STEPS = 10  # a closing gripper needs ~8 steps from fully open
OPEN_STEPS = 6
PHASE_TIMEOUT = 40  # steps before a phase whose target was not reached moves on anyway


class WaypointExpert:
    """A state machine over phases; `act()` returns the 7-D action for the current state."""

    def __init__(self, env: RobosuiteEnv) -> None:
        self.env = env
        self.task = env.suite_task
        self.plan = PLANS[self.task]
        self.phase = "approach"
        self.phase_steps = 0
        self.rest_z = env.object_pose(0)[0][2]  # the object's centre at rest on its support
        self.offset = np.zeros(3)  # gripper site - object centre, measured when the grasp closes
        self.yaw = 0.0
        self._hold_rotation = R_DOWN
        self._grasp_at = self._release_at = np.zeros(3)

    # -- goal of the task ---------------------------------------------------------------
    def _goal(self) -> tuple[np.ndarray, float]:
        """(x, y) over which to release and the object centre's height at release."""
        env = self.env.suite_env
        if self.task == "Stack":
            below, _ = self.env.object_pose(1)
            half_a, half_b = env.cubeA.size[2], env.cubeB.size[2]
            return below[:2], below[2] + half_b + half_a + self.plan.release_dz
        if self.task == "PickPlaceCan":
            # The can's quarter of bin 2 (success: its centre anywhere in it): the point of it nearest
            # to the arm that leaves room for the can (radius 3.3 cm) and the fingers.
            centre = env.target_bin_placements[env.object_id][:2]
            corner = centre - np.asarray(env.bin_size[:2]) / 4.0
            # Both bins stand at the same height: rest height over bin 1's floor, moved to bin 2.
            return corner + [0.06, 0.07], self.rest_z + (env.bin2_pos[2] - env.bin1_pos[2]) + self.plan.release_dz
        raise ValueError(f"{self.task} has no placing goal")

    def _target_rotation(self, obj: np.ndarray, obj_rot: np.ndarray) -> np.ndarray:
        """Fingers down, turned to the object's faces (a cube), or for a round object in a bin
        (the can) spread along the nearest bin wall, so that the open fingers miss it. Every
        gripper here closes along its site's x axis, which R_DOWN turns to world y."""
        if self.plan.symmetric_yaw > 0:
            yaw = np.arctan2(obj_rot[1, 0], obj_rot[0, 0])
            k = self.plan.symmetric_yaw
            self.yaw = (yaw + k / 2) % k - k / 2  # the nearest equivalent face turn
        elif self.task == "PickPlaceCan":
            env = self.env.suite_env
            half = np.asarray(env.bin_size[:2]) / 2.0
            gap = half - np.abs(obj[:2] - env.bin1_pos[:2])  # (2,) distance to the nearest x and y walls
            self.yaw = np.pi / 2 if gap[1] < gap[0] else 0.0  # near a y wall: fingers along x
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ R_DOWN

    # -- control ------------------------------------------------------------------------
    def _action(self, target: np.ndarray, rotation: np.ndarray, gripper: float) -> np.ndarray:
        pos_err = target - self.env.eef_pos()
        rot_err = _rotation_vector(rotation @ self.env.eef_rot().T)
        action = np.empty(7, dtype=np.float32)
        action[:3] = np.clip(1.5 * pos_err / MAX_DPOS, -1.0, 1.0)
        action[3:6] = np.clip(rot_err / MAX_DROT, -1.0, 1.0)
        action[6] = gripper
        return action

    def _next(self, phase: str) -> None:
        self.phase, self.phase_steps = phase, 0

    def _holding(self, obj: np.ndarray) -> bool:
        """The object still sits where it was grasped, relative to the hand."""
        return bool(np.linalg.norm(self.env.eef_pos() - obj - self.offset) < 0.03)

    def act(self) -> np.ndarray:
        plan, env = self.plan, self.env
        obj, obj_rot = env.object_pose(0)
        eef = env.eef_pos()
        self.phase_steps += 1
        timed_out = self.phase_steps > PHASE_TIMEOUT
        if self.phase in ("approach", "descend"):
            rotation = self._target_rotation(obj, obj_rot)
            self._hold_rotation = rotation
        else:
            rotation = self._hold_rotation

        if self.phase == "approach":
            target = obj + [0.0, 0.0, plan.above]
            err = target - eef
            turned = np.linalg.norm(_rotation_vector(rotation @ env.eef_rot().T)) < 0.1
            if (np.linalg.norm(err[:2]) < 0.01 and abs(err[2]) < 0.02 and turned) or timed_out:
                self._next("descend")
            return self._action(target, rotation, OPEN)
        if self.phase == "descend":
            target = obj + [0.0, 0.0, plan.grasp_dz]
            if np.linalg.norm(target - eef) < 0.008 or timed_out:
                self._next("close")
            return self._action(target, rotation, OPEN)
        if self.phase == "close":
            if self.phase_steps == 1:
                self._grasp_at = obj + [0.0, 0.0, plan.grasp_dz]
            if self.phase_steps >= CLOSE_STEPS:
                self.offset = eef - obj
                self._next("lift")
            return self._action(self._grasp_at, rotation, CLOSE)

        if self.phase in ("lift", "carry", "lower") and not self._holding(obj):
            self._next("approach")  # the grasp slipped: start again from above the object
            return self._action(eef + [0.0, 0.0, 0.02], rotation, OPEN)
        if self.phase == "lift":
            target = np.array([*self._grasp_at[:2], self.rest_z + plan.lift + self.offset[2]])
            if plan.place and (abs(target[2] - eef[2]) < 0.02 or timed_out):
                self._next("carry")
            return self._action(target, rotation, CLOSE)
        if self.phase == "carry":
            goal_xy, _ = self._goal()
            target = np.array([*(goal_xy + self.offset[:2]), self.rest_z + plan.lift + self.offset[2]])
            if np.linalg.norm(goal_xy - obj[:2]) < 0.015:  # no time-out: never release off the goal
                self._next("lower")
            return self._action(target, rotation, CLOSE)
        if self.phase == "lower":
            goal_xy, goal_z = self._goal()
            target = np.array([*(goal_xy + self.offset[:2]), goal_z + self.offset[2]])
            if abs(goal_z - obj[2]) < 0.01 or timed_out:
                self._release_at = target
                self._next("release")
            return self._action(target, rotation, CLOSE)
        if self.phase == "release":
            if self.phase_steps >= OPEN_STEPS:
                self._next("retreat")
            return self._action(self._release_at, rotation, OPEN)
        # retreat: straight up, open
        target = np.array([*self._release_at[:2], self._release_at[2] + 0.1])
        return self._action(target, rotation, OPEN)


def make_expert(env: RobosuiteEnv) -> WaypointExpert:
    return WaypointExpert(env)


def _rotation_vector(rotation: np.ndarray) -> np.ndarray:
    """(3, 3) rotation -> (3,) axis * angle."""
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(rotation, dtype=np.float64).ravel())
    vec = np.empty(3)
    mujoco.mju_quat2Vel(vec, quat, 1.0)
    return vec
