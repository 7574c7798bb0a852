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

    # -- ray casting ---------------------------------------------------------------------
    def clip_depths(self) -> tuple[float, float]:
        """The renders' near and far clipping depths along the optical axis, metres."""
        extent = self.model.stat.extent
        return float(self.model.vis.map.znear * extent), float(self.model.vis.map.zfar * extent)

    def cast_rays(self, view: str, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The surface each ray from the view's camera along `directions` (N, 3) (world) meets first,
        as the render shows it: geoms of the rendered groups, visible sites, nothing nearer than the
        near clipping plane. Returns distances (N,) in units of each direction (inf: nothing) and
        body ids (N,) (-1: nothing)."""
        model, data = self.model, self.data
        directions = np.ascontiguousarray(directions, dtype=np.float64).reshape(-1, 3)
        pose = self.camera_extrinsics(view)
        origin, forward = pose[:3, 3], pose[:3, 2]
        # The renderer clips everything nearer than znear along the optical axis: start there.
        with np.errstate(divide="ignore"):
            near = self.clip_depths()[0] / (directions @ forward)  # (N,) in direction units
        near = np.where(near > 0, near, 0.0)
        starts = origin + near[:, None] * directions  # (N, 3)
        hit = np.empty(len(directions))
        geoms = np.full(len(directions), -1, dtype=np.int32)
        groups = self._option.geomgroup
        for i in range(len(directions)):  # one C call per ray; mj_multiRay's culling misses geoms
            hit[i] = mujoco.mj_ray(model, data, starts[i], directions[i], groups, 1, -1, geoms[i : i + 1])
        # A ray that starts inside a geom (the wrist camera's near plane cuts through a handle) first
        # meets its inside, which the renderer culls: only rays that start within the bounding box of
        # the geom they hit can, and those step past such back faces.
        for i in np.flatnonzero(self._start_in_box(starts, hit, geoms)):
            hit[i], geoms[i] = self._first_front_face(starts[i], directions[i], hit[i], int(geoms[i]))
        found = hit >= 0
        dist = np.where(found, near + hit, np.inf)
        body = np.where(found, model.geom_bodyid[np.maximum(geoms, 0)], -1).astype(np.int64)
        self._cast_at_sites(origin, directions, near, dist, body)
        return dist, body

    def _start_in_box(self, starts: np.ndarray, hit: np.ndarray, geoms: np.ndarray) -> np.ndarray:
        """(N,) whether each ray's start lies in the bounding box of the closed geom it hit. All starts lie
        near the camera: first the geoms whose box, grown by the starts' spread, holds their mean."""
        model, data = self.model, self.data
        centre = starts.mean(axis=0)
        spread = float(np.max(np.linalg.norm(starts - centre, axis=1)))
        local = np.einsum("gji,gj->gi", data.geom_xmat.reshape(-1, 3, 3), centre - data.geom_xpos)  # (G, 3)
        box = model.geom_aabb  # (G, 6): centre, half-sizes in each geom's frame
        near_geoms = np.all(np.abs(local - box[:, :3]) <= box[:, 3:] + spread, axis=1)
        near_geoms &= (model.geom_type != mujoco.mjtGeom.mjGEOM_PLANE) & (
            model.geom_type != mujoco.mjtGeom.mjGEOM_HFIELD
        )
        maybe = np.flatnonzero((hit >= 0) & near_geoms[np.maximum(geoms, 0)])
        g = geoms[maybe]  # then each of those rays' own start in its geom's box
        own = np.einsum("nji,nj->ni", data.geom_xmat[g].reshape(-1, 3, 3), starts[maybe] - data.geom_xpos[g])
        inside = np.zeros(len(starts), dtype=bool)
        inside[maybe] = np.all(np.abs(own - box[g, :3]) <= box[g, 3:], axis=1)
        return inside

    def _first_front_face(self, start: np.ndarray, vec: np.ndarray, hit: float, geom: int) -> tuple[float, int]:
        """The first hit (distance, geom) along start + x vec that is not the inside of the geom the
        ray starts in; (-1, -1) when there is none."""
        step = 1e-7 / np.linalg.norm(vec)  # 0.1 um past each surface, in units of vec
        found = np.zeros(1, dtype=np.int32)
        for _ in range(8):  # a few nested insides at most
            if not self._inside(geom, start + (hit - step) * vec, vec, step):
                return hit, geom
            offset = hit + step
            x = mujoco.mj_ray(self.model, self.data, start + offset * vec, vec, self._option.geomgroup, 1, -1, found)
            if x < 0:
                return -1.0, -1
            hit, geom = offset + x, int(found[0])
        return hit, geom

    def _inside(self, geom: int, point: np.ndarray, vec: np.ndarray, step: float) -> bool:
        """Whether `point` is inside `geom`: an odd number of its surfaces lies ahead along vec."""
        model, data = self.model, self.data
        if model.geom_type[geom] in (mujoco.mjtGeom.mjGEOM_PLANE, mujoco.mjtGeom.mjGEOM_HFIELD):
            return False  # not closed: nothing is inside
        crossings = 0
        for _ in range(64):
            if model.geom_type[geom] == mujoco.mjtGeom.mjGEOM_MESH:
                x = mujoco.mj_rayMesh(model, data, geom, point, vec)
            else:
                x = mujoco.mju_rayGeom(
                    data.geom_xpos[geom], data.geom_xmat[geom], model.geom_size[geom], point, vec, model.geom_type[geom]
                )
            if x < 0:
                break
            crossings += 1
            point = point + (x + step) * vec
        return crossings % 2 == 1

    def _visible_sites(self) -> np.ndarray:
        """Ids of the sites the renders draw (an enabled site group, not transparent)."""
        model = self.model
        alpha = model.site_rgba[:, 3].copy()
        textured = model.site_matid >= 0  # as mj_ray treats geoms: a material's alpha replaces the rgba's
        alpha[textured] = model.mat_rgba[model.site_matid[textured], 3]
        enabled = np.asarray(self._option.sitegroup, dtype=bool)[np.clip(model.site_group, 0, 5)]
        return np.flatnonzero(enabled & (alpha > 0))

    def _cast_at_sites(
        self, origin: np.ndarray, directions: np.ndarray, near: np.ndarray, dist: np.ndarray, body: np.ndarray
    ) -> None:
        """Let visible sites (e.g. Meta-World's goal marker) take the rays they meet first; mj_ray sees
        only geoms. Only rays that pass a site's bounding sphere are intersected exactly."""
        model, data = self.model, self.data
        sites = self._visible_sites()
        if not sites.size:
            return
        size, kind = model.site_size[sites], model.site_type[sites]  # (S, 3), (S,)
        radius = np.where(
            kind == mujoco.mjtGeom.mjGEOM_SPHERE,
            size[:, 0],
            np.where(kind == mujoco.mjtGeom.mjGEOM_CAPSULE, size[:, 0] + size[:, 1], np.linalg.norm(size, axis=1)),
        )  # (S,) bounding radius: cylinders, ellipsoids and boxes by their half-size vector
        to_centre = data.site_xpos[sites] - origin  # (S, 3)
        along = to_centre @ directions.T / np.einsum("ni,ni->n", directions, directions)  # (S, N)
        miss = to_centre[:, None, :] - along[..., None] * directions  # (S, N, 3) centre to the ray's closest point
        for k, i in zip(*np.nonzero(np.einsum("sni,sni->sn", miss, miss) <= radius[:, None] ** 2), strict=True):
            site = sites[k]
            start = origin + near[i] * directions[i]
            x = mujoco.mju_rayGeom(data.site_xpos[site], data.site_xmat[site], size[k], start, directions[i], kind[k])
            if x >= 0 and near[i] + x < dist[i]:
                dist[i], body[i] = near[i] + x, model.site_bodyid[site]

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

    def cast_rays(self, view: str, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self._views.cast_rays(view, directions)  # distances (N,), body ids (N,)

    def clip_depths(self) -> tuple[float, float]:
        return self._views.clip_depths()

    def get_state(self) -> np.ndarray:
        return self._views.get_state()

    def set_state(self, state: np.ndarray) -> None:
        self._views.set_state(state)
