"""robosuite (1.4.1) as a gymnasium env behind anytraj's interface, rendered headless and fast.

One task id = one robosuite environment and one arm ("Lift-Panda", see `tasks.py`). Control is
robosuite's OSC_POSE controller with delta actions, 7-D in [-1, 1]:
`[dx, dy, dz, dax, day, daz, gripper]`, position deltas scaled to +-0.05 m and axis-angle rotation
deltas to +-0.5 rad per step (world frame), gripper -1 open / +1 close; 20 control steps per second.

Two views mirror LIBERO: robosuite's third-person `agentview` camera and the wrist camera
`robot0_eye_in_hand` as `eye_in_hand`. Frames come from our own `mujoco.Renderer`
(`MujocoViews`: shadows, reflections and anti-aliasing off, collision geoms hidden as robosuite
hides them), which reads rows top to bottom: the images are upright (robosuite's own renderer
returns them upside down, its "opengl" convention), so no flip is needed.

Observations (the Meta-World env's keys and widths, so the same policies read both):
  "<view>_rgb"      (H, W, 3) uint8
  "ee_pos"          (3,) gripper site position, world frame, metres
  "ee_ori"          (3,) its orientation as an axis-angle vector (LIBERO's "ee_ori")
  "gripper_states"  (1,) opening in [0, 1] (1 = open), the same for every gripper
  "joint_states"    (7,) arm joint positions, radians; zero-padded for 6-joint arms (UR5e)
  "object_state"    (7 x n_objects,) each object's position and quaternion (x, y, z, w)

`reset(seed=...)` seeds robosuite's object placement and joint noise (they draw from NumPy's
global generator, which is restored afterwards). The `robosuite` package is imported only when an
env is built.
"""

from __future__ import annotations

import contextlib
import logging
import warnings
from collections.abc import Iterator
from typing import Any, ClassVar

import mujoco
import numpy as np
from gymnasium import spaces

from anytraj.envs.base import Obs, observation_space_for
from anytraj.envs.mujoco_views import STATE_SPEC, STATE_SPEC_NAME, MujocoViews, MujocoViewsEnv
from anytraj.envs.robosuite.tasks import INSTRUCTIONS, VIEW_ONLY_EMBODIMENTS, split_task

SCENE_FIELDS = ("body_pos", "body_quat", "geom_size", "site_rgba")  # the model fields a reset changes (see `scene`)
ENV_NAME = "robosuite"  # the registered name, also stored in datasets (env_args, sim/ attrs)
CONTROLLER = "OSC_POSE"
CONTROL_FREQ = 20  # Hz: robosuite's default; 25 physics steps of 2 ms per env step

DEFAULT_VIEWS: dict[str, str] = {"agentview": "agentview", "eye_in_hand": "robot0_eye_in_hand"}
HIDDEN_GEOM_GROUPS = (0,)  # robosuite's collision geoms; visual geoms are group 1
UNDRAWN_GROUP = 4  # a geom group MuJoCo's default visual options never draw (3-5 are off)

ARM_JOINTS = 7  # joint_states width: the widest arm here (Panda, IIWA); narrower arms are zero-padded
PROPRIO_KEYS = ("ee_pos", "ee_ori", "gripper_states", "joint_states")

# The objects each task's expert and `object_state` read (robosuite body names).
OBJECT_BODIES: dict[str, tuple[str, ...]] = {
    "Lift": ("cube_main",),
    "Stack": ("cubeA_main", "cubeB_main"),
    "PickPlaceCan": ("Can_main",),
}

# Gripper opening from the first gripper joint: (qpos when fully open, qpos when fully closed
# on nothing), measured with each gripper's action held at -1 and +1.
GRIPPER_OPENING: dict[str, tuple[float, float]] = {
    "PandaGripper": (0.04, 0.0),
    "Robotiq85Gripper": (-0.027, 0.537),
    "Robotiq140Gripper": (0.014, 0.493),
}

# The seed under which robosuite builds every model: Lift draws its cube's size when the model
# is made, so every env of a task (in any process) must build the same one.
MODEL_SEED = 0


class _NoMacroNag(logging.Filter):
    """robosuite warns on every import that no private macro file exists: drop that."""

    def filter(self, record: logging.LogRecord) -> bool:
        return "macro" not in record.getMessage()


_NO_MACRO_NAG = _NoMacroNag()  # one instance: adding it again is a no-op


@contextlib.contextmanager
def seeded_global_numpy(seed: int) -> Iterator[None]:
    """Seed NumPy's global generator (robosuite samples from it), then put it back as it was.
    The seed is mixed first: MT19937 seeded with neighbouring integers (11, 12) draws nearly the
    same numbers a dozen draws in, where robosuite places objects."""
    saved = np.random.get_state()
    np.random.seed(np.random.SeedSequence(seed).generate_state(4))
    try:
        yield
    finally:
        np.random.set_state(saved)


def _make_robosuite_env(task: str, robot: str) -> Any:
    logging.getLogger("robosuite_logs").addFilter(_NO_MACRO_NAG)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # its logger's deprecated .warn() at import
        import robosuite

    controller = robosuite.load_controller_config(default_controller=CONTROLLER)
    with seeded_global_numpy(MODEL_SEED):
        return robosuite.make(
            task,
            robots=robot,
            controller_configs=controller,
            control_freq=CONTROL_FREQ,
            has_renderer=False,
            has_offscreen_renderer=False,  # frames come from MujocoViews
            use_camera_obs=False,
            use_object_obs=True,
            reward_shaping=False,
            ignore_done=True,  # the wrapper truncates at max_steps
            hard_reset=False,  # keep one MuJoCo model (the renderers hold it); reset re-samples placements
        )


class RobosuiteEnv(MujocoViewsEnv):
    """One robosuite task with one arm; every `reset(seed=...)` draws seeded object placements.

    Episodes never terminate (success is `info["success"]`, robosuite's `_check_success`); they are
    truncated after `max_steps` steps.
    """

    env_name = ENV_NAME
    action_dim = 7
    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": CONTROL_FREQ}
    render_mode = "rgb_array"

    def __init__(
        self,
        task: str,
        image_size: int | tuple[int, int] = 128,
        views: dict[str, str] | None = None,
        max_steps: int = 500,
    ) -> None:
        self.task = task
        self.suite_task, self.robot = split_task(task)
        self.instruction = INSTRUCTIONS[task]
        self.height, self.width = (image_size, image_size) if isinstance(image_size, int) else tuple(image_size)
        self.camera_names = dict(DEFAULT_VIEWS if views is None else views)
        self.views = tuple(self.camera_names)
        self.max_steps = max_steps
        self.action_space = spaces.Box(-1.0, 1.0, (self.action_dim,), dtype=np.float32)

        self._env = _make_robosuite_env(self.suite_task, VIEW_ONLY_EMBODIMENTS.get(self.robot, self.robot))
        self.model, self.data = self._env.sim.model._model, self._env.sim.data._data
        if self.robot in VIEW_ONLY_EMBODIMENTS:
            _draw_only_the_gripper(self.model)
        arm = self._env.robots[0]
        if arm.action_dim != self.action_dim:
            raise RuntimeError(f"{task}: robosuite's {CONTROLLER} action has {arm.action_dim} dims, expected 7")
        self._arm_qpos = np.asarray(arm._ref_joint_pos_indexes)  # (n_joints,) qpos addresses
        self._gripper_qpos = int(arm._ref_gripper_joint_pos_indexes[0])
        self._gripper_range = GRIPPER_OPENING[type(arm.gripper).__name__]
        self._eef_site = int(arm.eef_site_id)
        self._object_bodies = tuple(self.model.body(name).id for name in OBJECT_BODIES[self.suite_task])
        low_dim = {
            "ee_pos": 3,
            "ee_ori": 3,
            "gripper_states": 1,
            "joint_states": ARM_JOINTS,
            "object_state": 7 * len(self._object_bodies),
        }
        self.observation_space = observation_space_for(self.views, self.height, self.width, low_dim)
        self._views = MujocoViews(
            self.model, self.data, self.camera_names, self.height, self.width, hidden_geom_groups=HIDDEN_GEOM_GROUPS
        )
        self._steps = 0
        self._started = False
        self._expert: Any = None
        self.last_seed: int | None = None  # the seed of the current episode
        self._closed = False

    # -- episode -------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Obs, dict[str, Any]]:
        """A fresh scene from `seed`; with `seed=None`, the seed is drawn from `self.np_random`.
        info["seed"] is the episode's seed: `reset(seed=info["seed"])` replays the episode."""
        super().reset(seed=seed)
        if seed is None:
            seed = int(self.np_random.integers(2**31 - 1))
        with seeded_global_numpy(int(seed)):
            self._env.reset()
        mujoco.mj_forward(self.model, self.data)
        self.last_seed = int(seed)
        self._steps = 0
        self._started = True
        self._expert = None  # a new episode: the scripted expert starts its plan again
        return self._observe(), {"seed": self.last_seed, "success": False}

    def step(self, action: np.ndarray) -> tuple[Obs, float, bool, bool, dict[str, Any]]:
        if not self._started:
            raise RuntimeError(f"{self.task}: call reset(seed=...) before step()")
        action = self.checked_action(action)
        self._env.step(action.astype(np.float64))
        # robosuite's last physics step leaves body poses one sub-step behind the state: bring
        # them up to date, so that a frame renders exactly as its stored state restores.
        mujoco.mj_forward(self.model, self.data)
        self._steps += 1
        success = bool(self._env._check_success())
        reward = float(self._env.reward(action))
        truncated = self._steps >= self.max_steps
        return self._observe(), reward, False, truncated, {"success": success}

    def expert_action(self) -> np.ndarray:
        """The scripted waypoint expert's action (7,) for the current state (see `experts.py`)."""
        from anytraj.envs.robosuite.experts import make_expert

        if self._expert is None:
            self._expert = make_expert(self)
        return self._expert.act()

    def _observe(self) -> Obs:
        obs: Obs = {f"{view}_rgb": self.render(view) for view in self.views}
        obs["ee_pos"] = self.eef_pos().astype(np.float32)  # (3,)
        obs["ee_ori"] = _axis_angle(self.eef_rot()).astype(np.float32)  # (3,)
        obs["gripper_states"] = np.array([self.gripper_opening()], dtype=np.float32)  # (1,)
        joints = np.zeros(ARM_JOINTS, dtype=np.float32)
        joints[: len(self._arm_qpos)] = self.data.qpos[self._arm_qpos]
        obs["joint_states"] = joints  # (7,)
        obs["object_state"] = np.concatenate(
            [np.concatenate([self.data.xpos[b], self.data.xquat[b][[1, 2, 3, 0]]]) for b in self._object_bodies]
        ).astype(np.float32)  # (7 n,)
        return obs

    # -- what the expert and the observations read ---------------------------------------
    def eef_pos(self) -> np.ndarray:
        """(3,) the gripper site (between the fingers), world frame."""
        return self.data.site_xpos[self._eef_site].copy()

    def eef_rot(self) -> np.ndarray:
        """(3, 3) the gripper site's rotation, world frame."""
        return self.data.site_xmat[self._eef_site].reshape(3, 3).copy()

    def gripper_opening(self) -> float:
        """1 = fully open, 0 = fully closed (on nothing)."""
        q_open, q_closed = self._gripper_range
        return float(np.clip((self.data.qpos[self._gripper_qpos] - q_closed) / (q_open - q_closed), 0.0, 1.0))

    def object_pose(self, index: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """World position (3,) and rotation (3, 3) of the task's `index`-th object."""
        body = self._object_bodies[index]
        return self.data.xpos[body].copy(), self.data.xmat[body].reshape(3, 3).copy()

    @property
    def suite_env(self) -> Any:
        """The wrapped robosuite environment (for task-specific facts such as bin placements)."""
        return self._env

    def env_args(self) -> dict[str, Any]:
        image_size = self.height if self.height == self.width else [self.height, self.width]
        return {
            "env_name": self.env_name,
            "type": self.env_name,
            "env_kwargs": {"image_size": image_size, "views": dict(self.camera_names), "max_steps": self.max_steps},
        }

    def scene(self) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """What rebuilds this episode's scene: the model fields a reset may change (robosuite moves
        visual-only objects such as PickPlace's bin markers through the model, and toggles site
        colours) plus the names and versions that make the model."""
        arrays = self.model_fields(SCENE_FIELDS)  # each (n, k) for its nbody / ngeom / nsite
        attrs = {
            "simulator": self.env_name,
            "robosuite_env": self.suite_task,
            "robot": self.robot,
            "gripper": type(self._env.robots[0].gripper).__name__,
            "controller": CONTROLLER,
            "control_freq": CONTROL_FREQ,
            "robosuite_version": _version("robosuite"),
            "mujoco_version": mujoco.__version__,
            "state_spec": STATE_SPEC,
            "state_spec_name": STATE_SPEC_NAME,
            "cameras": ",".join(f"{v}={c}" for v, c in self.camera_names.items()),
        }
        return arrays, attrs

    def restore_scene(self, arrays: dict[str, np.ndarray]) -> None:
        """Put back the model fields of a stored episode (see `scene`)."""
        self.restore_model_fields(arrays, SCENE_FIELDS)
        self._expert = None

    @classmethod
    def from_episode(cls, episode: Any) -> RobosuiteEnv:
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
        env = cls(episode.task, image_size=(height, width), views=cameras)
        env.load_episode(episode)
        return env

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._views.close()
            self._env.close()


def _draw_only_the_gripper(model: mujoco.MjModel) -> None:
    """Move the arm's, its base's and its mount's geoms to a group no view draws (RGB, depth and
    segmentation alike); the gripper (robosuite's "gripper0_" bodies) stays. Physics is untouched:
    collisions do not depend on geom groups."""
    for geom in range(model.ngeom):
        body = model.body(model.geom_bodyid[geom]).name
        if body.startswith(("robot0_", "mount0_")):
            model.geom_group[geom] = UNDRAWN_GROUP


def _axis_angle(rotation: np.ndarray) -> np.ndarray:
    """(3, 3) rotation -> (3,) axis * angle, angle in [0, pi]."""
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(rotation, dtype=np.float64).ravel())
    vec = np.empty(3)
    mujoco.mju_quat2Vel(vec, quat, 1.0)
    return vec


def _version(package: str) -> str:
    from importlib.metadata import version

    return version(package)
