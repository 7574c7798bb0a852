"""Cameras, renders and full state of any MuJoCo scene: what envs and the exact tracker share.

`MujocoViews` renders named views of a (model, data) pair fast (shadows, reflections and
anti-aliasing off), upright, with depth and per-pixel body ids, and saves and restores the full
simulator state. Meta-World's env uses it; so can a hand-built test scene or another MuJoCo
simulator.
"""

from __future__ import annotations

import atexit
import weakref

import mujoco
import numpy as np

from anytraj.envs.base import SimulatorStateEnv
from anytraj.envs.camera import intrinsics_from_fovy, mujoco_camera_to_world

# The full state stored per frame: robomimic's [time, qpos, qvel] first, then act and the
# mocap targets (Meta-World drives the Sawyer hand through a mocap body).
STATE_SPEC = int(
    mujoco.mjtState.mjSTATE_FULLPHYSICS | mujoco.mjtState.mjSTATE_MOCAP_POS | mujoco.mjtState.mjSTATE_MOCAP_QUAT
)
STATE_SPEC_NAME = "mjSTATE_FULLPHYSICS|mjSTATE_MOCAP_POS|mjSTATE_MOCAP_QUAT"

# Renderers freed by the garbage collector during interpreter shutdown, after EGL itself is
# terminated, print EGLError tracebacks. Close every live one at exit instead, from a hook
# registered after MuJoCo's own EGL teardown hook (atexit runs hooks last-in, first-out).
_LIVE: weakref.WeakSet[MujocoViews] = weakref.WeakSet()
_hook_registered = False


def _close_all() -> None:
    for views in list(_LIVE):
        views.close()


class MujocoViews:
    """Named camera views of one MuJoCo model, e.g. {"agentview": "corner2"}."""

    def __init__(
        self,
        model: mujoco.MjModel,
        data: mujoco.MjData,
        cameras: dict[str, str],
        height: int,
        width: int,
        rotate_180: frozenset[str] = frozenset(),
        hidden_geom_groups: tuple[int, ...] = (),
    ) -> None:
        self.model, self.data = model, data
        self.cameras = dict(cameras)
        self.height, self.width = height, width
        self.rotate_180 = rotate_180  # camera names whose image MuJoCo renders upside-down
        # Geom groups left out of every render (robosuite: group 0, its collision meshes).
        self.hidden_geom_groups = tuple(hidden_geom_groups)
        self._option = mujoco.MjvOption()
        for group in self.hidden_geom_groups:
            self._option.geomgroup[group] = 0
        known = {model.camera(i).name for i in range(model.ncam)}
        for view, cam in self.cameras.items():
            if cam not in known:
                raise ValueError(f"view {view!r}: camera {cam!r} not in the scene; cameras: {sorted(known)}")
        # Anti-aliasing off must be set before a renderer allocates its buffers.
        model.vis.quality.offsamples = 0
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, width)
        model.vis.global_.offheight = max(model.vis.global_.offheight, height)
        self._rgb = mujoco.Renderer(model, height, width)
        self._depth: mujoco.Renderer | None = None
        self._seg: mujoco.Renderer | None = None
        global _hook_registered
        _LIVE.add(self)
        if not _hook_registered:
            atexit.register(_close_all)
            _hook_registered = True

    # -- rendering -----------------------------------------------------------------------
    def _render_with(self, renderer: mujoco.Renderer, view: str) -> np.ndarray:
        cam = self.cameras[view]
        renderer.update_scene(self.data, camera=cam, scene_option=self._option)
        renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        image = renderer.render()
        if cam in self.rotate_180:
            image = image[::-1, ::-1]
        return np.ascontiguousarray(image)

    def render(self, view: str) -> np.ndarray:
        """(H, W, 3) uint8, upright."""
        return self._render_with(self._rgb, view)

    def render_depth(self, view: str) -> np.ndarray:
        """(H, W) float32 depth along the optical axis, metres."""
        if self._depth is None:
            self._depth = mujoco.Renderer(self.model, self.height, self.width)
            self._depth.enable_depth_rendering()
        return self._render_with(self._depth, view).astype(np.float32)

    def render_segmentation(self, view: str) -> np.ndarray:
        """(H, W) int32 id of the body each pixel shows (geoms and sites); -1 where nothing is."""
        if self._seg is None:
            self._seg = mujoco.Renderer(self.model, self.height, self.width)
            self._seg.enable_segmentation_rendering()
        seg = self._render_with(self._seg, view)  # (H, W, 2): object id, object type
        ids, types = seg[..., 0], seg[..., 1]
        body = np.full(ids.shape, -1, dtype=np.int32)
        is_geom = (types == int(mujoco.mjtObj.mjOBJ_GEOM)) & (ids >= 0)
        is_site = (types == int(mujoco.mjtObj.mjOBJ_SITE)) & (ids >= 0)
        body[is_geom] = self.model.geom_bodyid[ids[is_geom]]
        body[is_site] = self.model.site_bodyid[ids[is_site]]
        return body

    # -- geometry ------------------------------------------------------------------------
    def camera_intrinsics(self, view: str) -> np.ndarray:
        """(3, 3) K in pixels of the upright image."""
        cam_id = self.model.camera(self.cameras[view]).id
        return intrinsics_from_fovy(float(self.model.cam_fovy[cam_id]), self.height, self.width)

    def camera_extrinsics(self, view: str) -> np.ndarray:
        """(4, 4) camera-to-world, OpenCV axes, of the current frame's upright camera."""
        cam = self.cameras[view]
        cam_id = self.model.camera(cam).id
        return mujoco_camera_to_world(self.data.cam_xpos[cam_id], self.data.cam_xmat[cam_id], cam in self.rotate_180)

    def body_poses(self) -> tuple[np.ndarray, np.ndarray]:
        """World positions (nbody, 3) and rotation matrices (nbody, 3, 3) of every body."""
        return self.data.xpos.copy(), self.data.xmat.reshape(-1, 3, 3).copy()

    # -- state ---------------------------------------------------------------------------
    def get_state(self) -> np.ndarray:
        state = np.empty(mujoco.mj_stateSize(self.model, STATE_SPEC), dtype=np.float64)
        mujoco.mj_getState(self.model, self.data, state, STATE_SPEC)
        return state

    def set_state(self, state: np.ndarray) -> None:
        """Restore a state and recompute kinematics (nothing is integrated)."""
        state = np.asarray(state, dtype=np.float64)
        expected = mujoco.mj_stateSize(self.model, STATE_SPEC)
        if state.shape != (expected,):
            raise ValueError(f"simulator state must have shape ({expected},) for this model, got {state.shape}")
        mujoco.mj_setState(self.model, self.data, state, STATE_SPEC)
        mujoco.mj_forward(self.model, self.data)

    def close(self) -> None:
        for renderer in (self._rgb, self._depth, self._seg):
            if renderer is not None:
                renderer.close()
        self._rgb = self._depth = self._seg = None


class MujocoViewsEnv(SimulatorStateEnv):
    """A `SimulatorStateEnv` whose frames, geometry and state come from a `MujocoViews` in `self._views`
    (Meta-World's, robosuite's and LIBERO's envs): the delegation and the action check they share."""

    _views: MujocoViews

    def checked_action(self, action: np.ndarray) -> np.ndarray:
        """`action` as (action_dim,) float32 clipped to [-1, 1]; a wrong shape or NaN/inf raises, naming the task."""
        action = np.asarray(action, dtype=np.float32)
        if action.shape != (self.action_dim,):
            raise ValueError(f"{self.task}: action must have shape ({self.action_dim},), got {action.shape}")
        if not np.all(np.isfinite(action)):
            raise ValueError(f"{self.task}: action contains NaN or inf: {action}")
        return np.clip(action, -1.0, 1.0)

    def model_fields(self, keys: tuple[str, ...]) -> dict[str, np.ndarray]:
        """Copies of the named MjModel arrays (the scene fields a reset may change), for `scene()`."""
        return {key: getattr(self._views.model, key).copy() for key in keys}

    def restore_model_fields(self, arrays: dict[str, np.ndarray], keys: tuple[str, ...]) -> None:
        """Put back stored MjModel arrays; a shape that differs from this model's raises, naming the field."""
        for key in keys:
            target = getattr(self._views.model, key)
            if target.shape != arrays[key].shape:
                raise ValueError(f"stored sim/scene/{key} has shape {arrays[key].shape}, this model has {target.shape}")
            target[:] = arrays[key]

    def render(self, view: str | None = None) -> np.ndarray:
        return self._views.render(view or self.views[0])  # (H, W, 3) uint8

    def render_depth(self, view: str) -> np.ndarray:
        return self._views.render_depth(view)  # (H, W) float32 metres

    def render_segmentation(self, view: str) -> np.ndarray:
        return self._views.render_segmentation(view)  # (H, W) int32 body ids

    def camera_intrinsics(self, view: str) -> np.ndarray:
        return self._views.camera_intrinsics(view)

    def camera_extrinsics(self, view: str) -> np.ndarray:
        return self._views.camera_extrinsics(view)

    def body_poses(self) -> tuple[np.ndarray, np.ndarray]:
        return self._views.body_poses()

    def get_state(self) -> np.ndarray:
        return self._views.get_state()

    def set_state(self, state: np.ndarray) -> None:
        self._views.set_state(state)
