"""LIBERO (hf-libero 0.1.4 on robosuite 1.4.1) as a gymnasium env behind anytraj's interface.

One task id = one LIBERO task, named as LIBERO names it (its BDDL file's stem, e.g.
"open_the_middle_drawer_of_the_cabinet", "KITCHEN_SCENE3_turn_on_the_stove"); `task_table.py` lists
them per suite. The scene is LIBERO's own (its problem class built from the task's BDDL file, the
table-mounted Panda), with LIBERO's controller: OSC_POSE, 7-D delta actions in [-1, 1]
`[dx, dy, dz, dax, day, daz, gripper]`, 20 control steps per second.

**Episodes start from LIBERO's official initial states**: `reset(seed=s)` restores the task's fixed
initial state `s mod 50` (LIBERO ships 50 per task in `init_files/`) after LIBERO's seeded reset,
then takes LIBERO's 5 settling steps with a zero action (as its evaluation does). The benchmark's
evaluation therefore runs episode e from initial state e (`EnvSpec.fixed_initial_states`).

Frames come from anytraj's `MujocoViews` (upright: LIBERO's own renderer returns them upside down;
shadows, reflections and anti-aliasing off; collision geoms hidden), views `agentview` and
`eye_in_hand` (LIBERO's `agentview` and `robot0_eye_in_hand` cameras).

Observations, with the keys, widths and meaning of LIBERO's demonstration files, so that a policy
trained on `import-libero` data runs here:
  "<view>_rgb"      (H, W, 3) uint8
  "gripper_states"  (2,) the two finger joints (robot0_gripper_qpos); with "joint_states", the paper's proprio
  "joint_states"    (7,) arm joint positions (robot0_joint_pos)
  "ee_pos"          (3,) end-effector position; "ee_ori" (3,) its axis-angle; "ee_states" (6,) both
  "robot_states"    (9,) gripper qpos, eef pos, eef quat (LIBERO's get_robot_state_vector)

The full state is LIBERO's: `MjSim.get_state().flatten()` = [time, qpos, qvel], the format of the
`states` of its demonstration files and of its initial states, so stored LIBERO states replay here.
"""

from __future__ import annotations

import contextlib
import re
import warnings
from pathlib import Path
from typing import Any, ClassVar

import mujoco
import numpy as np
from gymnasium import spaces

from anytraj.envs.base import Obs, observation_space_for
from anytraj.envs.libero.package import assets_dir, import_libero
from anytraj.envs.libero.task_table import SUITES, TASKS
from anytraj.envs.mujoco_views import MujocoViews, MujocoViewsEnv

SCENE_FIELDS = ("body_pos", "body_quat", "geom_rgba", "site_rgba")  # the model fields a reset changes (see `scene`)
ENV_NAME = "libero"
CONTROLLER = "OSC_POSE"
CONTROL_FREQ = 20
DEFAULT_VIEWS: dict[str, str] = {"agentview": "agentview", "eye_in_hand": "robot0_eye_in_hand"}
HIDDEN_GEOM_GROUPS = (0,)  # robosuite's collision geoms
PROPRIO_KEYS = ("gripper_states", "joint_states")  # the paper's proprio on LIBERO
LOW_DIM = {"gripper_states": 2, "joint_states": 7, "ee_pos": 3, "ee_ori": 3, "ee_states": 6, "robot_states": 9}
STATE_SPEC_NAME = "LIBERO: MjSim.get_state().flatten() (time, qpos, qvel)"
SETTLE_STEPS = 5  # zero-action steps after restoring an initial state (LIBERO's evaluation does 5)
MODEL_SEED = 0  # the NumPy seed under which every env of a task builds its model

# The step budgets commonly used per suite (LIBERO's evaluation scripts); max_steps defaults to these.
SUITE_MAX_STEPS = {"libero_spatial": 220, "libero_object": 280, "libero_goal": 300, "libero_10": 520, "libero_90": 400}


def suite_of(task: str) -> str:
    return next(suite for suite, tasks in SUITES.items() if task in tasks)


@contextlib.contextmanager
def _seeded_global_numpy(seed: int):
    """LIBERO's placement samplers draw from NumPy's global generator: seed it, then put it back."""
    saved = np.random.get_state()
    np.random.seed(np.random.SeedSequence(seed).generate_state(4))
    try:
        yield
    finally:
        np.random.set_state(saved)


def _bddl_path(task: str) -> str:
    libero = import_libero()
    return str(Path(libero.get_libero_path("bddl_files")) / TASKS[task]["bddl_file"])


def _make_libero_env(task: str) -> Any:
    libero = import_libero()  # first: it quiets robosuite's import
    import robosuite
    from libero.libero.envs import TASK_MAPPING
    from libero.libero.envs.bddl_utils import get_problem_info

    bddl = _bddl_path(task)
    problem = get_problem_info(bddl)["problem_name"]
    controller = robosuite.load_controller_config(default_controller=CONTROLLER)
    with _seeded_global_numpy(MODEL_SEED), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = TASK_MAPPING[problem](
            bddl,
            robots=["Panda"],  # LIBERO mounts it ("MountedPanda") as its own environments do
            controller_configs=controller,
            control_freq=CONTROL_FREQ,
            has_renderer=False,
            has_offscreen_renderer=False,  # frames come from MujocoViews
            use_camera_obs=False,
            ignore_done=True,
            hard_reset=False,  # one MuJoCo model per env (the renderers hold it)
            horizon=10**9,  # the wrapper truncates at max_steps
            camera_names=list(DEFAULT_VIEWS.values()),
        )
    del libero
    return env


def load_initial_states(task: str) -> np.ndarray:
    """LIBERO's fixed initial states of a task, (50, S) float64 (its `.pruned_init` file)."""
    import torch

    libero = import_libero()
    path = Path(libero.get_libero_path("init_states")) / TASKS[task]["init_states_file"]
    return np.asarray(torch.load(path, weights_only=False), dtype=np.float64)


class LiberoEnv(MujocoViewsEnv):
    """One LIBERO task; `reset(seed=s)` starts from its official initial state s mod 50.

    Episodes never terminate (success is `info["success"]`, LIBERO's BDDL goal check); they are
    truncated after `max_steps` steps (default: the suite's common budget)."""

    env_name = ENV_NAME
    action_dim = 7
    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": CONTROL_FREQ}
    render_mode = "rgb_array"

    def __init__(
        self,
        task: str,
        image_size: int | tuple[int, int] = 128,
        views: dict[str, str] | None = None,
        max_steps: int | None = None,
    ) -> None:
        if task not in TASKS:
            raise ValueError(f"unknown LIBERO task {task!r} (see `anytraj tasks --env libero`)")
        self.task = task
        self.suite = suite_of(task)
        self.instruction = TASKS[task]["instruction"]
        self.height, self.width = (image_size, image_size) if isinstance(image_size, int) else tuple(image_size)
        self.camera_names = dict(DEFAULT_VIEWS if views is None else views)
        self.views = tuple(self.camera_names)
        self.max_steps = int(max_steps or SUITE_MAX_STEPS[self.suite])
        self.action_space = spaces.Box(-1.0, 1.0, (self.action_dim,), dtype=np.float32)
        self.observation_space = observation_space_for(self.views, self.height, self.width, LOW_DIM)

        self._env = _make_libero_env(task)
        self.initial_states = load_initial_states(task)  # (50, S)
        self._bind_model()
        self._steps = 0
        self._started = False
        self.last_seed: int | None = None
        self._closed = False

    def _bind_model(self) -> None:
        """(Re)attach the renderers to the env's current MuJoCo model (it is new after an XML reload)."""
        self.model, self.data = self._env.sim.model._model, self._env.sim.data._data
        self._views = MujocoViews(
            self.model, self.data, self.camera_names, self.height, self.width, hidden_geom_groups=HIDDEN_GEOM_GROUPS
        )

    # -- episode -------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Obs, dict[str, Any]]:
        """LIBERO's reset seeded with `seed`, then the official initial state `seed mod 50` and 5 settling
        steps. info["init_state"] is its index; `reset(seed=info["seed"])` replays the episode."""
        super().reset(seed=seed)
        if seed is None:
            seed = int(self.np_random.integers(2**31 - 1))
        index = int(seed) % len(self.initial_states)
        with _seeded_global_numpy(int(seed)):
            self._env.reset()
        self._restore(self.initial_states[index])
        for _ in range(SETTLE_STEPS):
            self._env.step(np.zeros(self.action_dim))
        mujoco.mj_forward(self.model, self.data)
        self.last_seed = int(seed)
        self._steps = 0
        self._started = True
        return self._observe(), {"seed": self.last_seed, "init_state": index, "success": self._success()}

    def step(self, action: np.ndarray) -> tuple[Obs, float, bool, bool, dict[str, Any]]:
        if not self._started:
            raise RuntimeError(f"{self.task}: call reset(seed=...) before step()")
        action = self.checked_action(action)
        self._env.step(action.astype(np.float64))
        # robosuite's last physics step leaves body poses one sub-step behind the state: bring them
        # up to date, so that a frame renders exactly as its stored state restores.
        mujoco.mj_forward(self.model, self.data)
        self._steps += 1
        success = self._success()
        return self._observe(), float(success), False, self._steps >= self.max_steps, {"success": success}

    def _success(self) -> bool:
        return bool(self._env._check_success())

    def _observe(self) -> Obs:
        from robosuite.utils.transform_utils import quat2axisangle

        raw = self._env._get_observations(force_update=True)
        obs: Obs = {f"{view}_rgb": self.render(view) for view in self.views}
        ee_pos = np.asarray(raw["robot0_eef_pos"], dtype=np.float64)
        ee_ori = quat2axisangle(np.asarray(raw["robot0_eef_quat"], dtype=np.float64))
        obs["gripper_states"] = np.asarray(raw["robot0_gripper_qpos"], dtype=np.float32)  # (2,)
        obs["joint_states"] = np.asarray(raw["robot0_joint_pos"], dtype=np.float32)  # (7,)
        obs["ee_pos"] = ee_pos.astype(np.float32)  # (3,)
        obs["ee_ori"] = ee_ori.astype(np.float32)  # (3,)
        obs["ee_states"] = np.concatenate([ee_pos, ee_ori]).astype(np.float32)  # (6,)
        obs["robot_states"] = np.concatenate(
            [raw["robot0_gripper_qpos"], raw["robot0_eef_pos"], raw["robot0_eef_quat"]]
        ).astype(np.float32)  # (9,)
        return obs

    def env_args(self) -> dict[str, Any]:
        image_size = self.height if self.height == self.width else [self.height, self.width]
        return {
            "env_name": self.env_name,
            "type": self.env_name,
            "env_kwargs": {"image_size": image_size, "views": dict(self.camera_names), "max_steps": self.max_steps},
        }

    # -- state (LIBERO's format; rendering and geometry come from MujocoViewsEnv) ----------
    def get_state(self) -> np.ndarray:
        """LIBERO's state (1 + nq + nv,) float64: [time, qpos, qvel]."""
        return np.asarray(self._env.sim.get_state().flatten(), dtype=np.float64)

    def set_state(self, state: np.ndarray) -> None:
        state = np.asarray(state, dtype=np.float64)
        size = 1 + self.model.nq + self.model.nv
        if state.shape != (size,):
            raise ValueError(
                f"{self.task}: a LIBERO state here has shape ({size},) (time, qpos, qvel), got {state.shape}"
            )
        self._restore(state)

    def _restore(self, state: np.ndarray) -> None:
        """Set [time, qpos, qvel], recompute kinematics and LIBERO's object states (e.g. a stove's flame),
        as LIBERO's `set_init_state` does."""
        self._env.sim.set_state_from_flattened(state)
        self._env.sim.forward()
        self._env._post_process()
        mujoco.mj_forward(self.model, self.data)

    def scene(self) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """What rebuilds this episode's scene: the model fields LIBERO's reset moves (fixtures are placed
        through the model, not the state) or its object states toggle (colours), plus names and versions."""
        arrays = self.model_fields(SCENE_FIELDS)  # each (n, k) for its nbody / ngeom / nsite
        attrs = {
            "simulator": self.env_name,
            "libero_task": self.task,
            "bddl_file": TASKS[self.task]["bddl_file"],
            "controller": CONTROLLER,
            "control_freq": CONTROL_FREQ,
            "hf_libero_version": _version("hf-libero"),
            "robosuite_version": _version("robosuite"),
            "mujoco_version": mujoco.__version__,
            "state_spec_name": STATE_SPEC_NAME,
            "cameras": ",".join(f"{v}={c}" for v, c in self.camera_names.items()),
        }
        return arrays, attrs

    def restore_scene(self, arrays: dict[str, np.ndarray]) -> None:
        self.restore_model_fields(arrays, SCENE_FIELDS)

    def load_model_xml(self, xml: str) -> None:
        """Rebuild the scene from a model XML as LIBERO's demonstration files store it (`model_file`),
        its mesh and texture paths moved to this machine's robosuite and LIBERO assets."""
        self._views.close()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            self._env.reset_from_xml_string(relocate_asset_paths(xml))
        self._bind_model()

    @classmethod
    def from_episode(cls, episode: Any) -> LiberoEnv:
        """A new env in the scene of a stored episode: collected here (its seeded reset and stored scene
        arrays), or imported from LIBERO's files (its `model_file` XML), ready for `set_state(states[t])`."""
        cameras, (height, width) = cls.stored_views(episode)
        attrs = episode.sim_attrs
        if attrs.get("state_spec_name", STATE_SPEC_NAME) != STATE_SPEC_NAME:
            raise ValueError(f"stored state spec {attrs.get('state_spec_name')!r} is not {STATE_SPEC_NAME!r}")
        if "scene/body_pos" not in episode.sim and "model_file" not in attrs:
            raise ValueError(
                f"episode of task {episode.task!r} stores neither a scene (sim/scene) nor LIBERO's model_file: "
                "its scene cannot be rebuilt"
            )
        env = cls(episode.task, image_size=(height, width), views=cameras)
        env.load_episode(episode)
        return env

    def load_episode(self, episode: Any) -> None:
        """Put this env into a stored episode's scene: collected here (seeded reset + scene arrays) or
        imported from LIBERO's files (its own model XML, which places the fixtures)."""
        if "scene/body_pos" in episode.sim:
            super().load_episode(episode)
        else:
            self.load_model_xml(str(episode.sim_attrs["model_file"]))

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._views.close()
            self._env.close()


_ASSET_ROOTS = (("robosuite", re.compile(r".*/robosuite/(models/assets/.*)$")),
                ("libero", re.compile(r".*/(?:libero/)?assets/(.*)$")))  # fmt: skip


def relocate_asset_paths(xml: str) -> str:
    """A LIBERO model XML with every mesh/texture `file` path moved from the machine that recorded it to
    this one: robosuite's own assets to the installed robosuite, LIBERO's to `assets_dir()`."""
    import xml.etree.ElementTree as ET

    import robosuite

    robosuite_root = Path(robosuite.__file__).parent
    libero_assets = assets_dir()
    root = ET.fromstring(xml)
    for element in root.iter():
        path = element.get("file")
        if path is None:
            continue
        for kind, pattern in _ASSET_ROOTS:
            match = pattern.match(path)
            if match:
                base = robosuite_root if kind == "robosuite" else libero_assets
                element.set("file", str(base / match.group(1)))
                break
    return ET.tostring(root, encoding="unicode")


def _version(package: str) -> str:
    from importlib.metadata import version

    return version(package)
