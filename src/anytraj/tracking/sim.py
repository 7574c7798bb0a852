"""Exact point tracks from the simulator's own geometry (the `sim` tracker).

For each query at its query frame: restore that frame's state, find the surface the query shows
and express that 3-D point in the frame of the body it belongs to. At every frame: move the point
with its body's pose, project it with that frame's camera, and decide whether it is visible.
Static background points sit on the world body and stay put under a fixed camera.

Two geometries (`geometry`):
- "ray" (default): a ray cast through the query's own sub-pixel position finds its surface, and a
  ray cast from the camera to the point finds whether anything the render shows lies in front of
  it. Exact at silhouettes too, and nothing is rendered.
- "pixel": the rendered depth and segmentation of the pixel that contains the query, and a depth
  test against the 4 pixel centres around the point. Near silhouettes a query can land on the
  neighbouring surface, and points up to ~1 px behind an occluder stay visible. It is what made
  the tracks of every benchmark result committed before ray casting; the benchmark keeps it.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, Protocol

import numpy as np

from anytraj.envs.camera import project, unproject
from anytraj.tracking.base import TrackContext, Tracker, check_track_inputs, register_tracker

WORLD_BODY = 0
GEOMETRIES = ("ray", "pixel")
# A surface in front of a point by less than this share of its distance is the point's own (round-off).
RAY_SLACK = 1e-6


class Scene(Protocol):
    """What the tracker needs of a simulator (`envs.mujoco_views.MujocoViews` provides it; the
    "pixel" geometry needs neither `cast_rays` nor `clip_depths`)."""

    height: int
    width: int

    def set_state(self, state: np.ndarray) -> None: ...
    def render_depth(self, view: str) -> np.ndarray: ...
    def render_segmentation(self, view: str) -> np.ndarray: ...
    def camera_intrinsics(self, view: str) -> np.ndarray: ...
    def camera_extrinsics(self, view: str) -> np.ndarray: ...
    def body_poses(self) -> tuple[np.ndarray, np.ndarray]: ...
    def cast_rays(self, view: str, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...
    def clip_depths(self) -> tuple[float, float]: ...


@dataclass
class SimTrackerParams:
    geometry: str = "ray"  # "ray" (exact) or "pixel" (see the module docstring)
    # "pixel" only: a point counts as occluded when a rendered surface lies more than this far in
    # front of it: 5 mm plus 1 % of its depth absorbs depth-buffer precision and the half-pixel
    # offset between a point and the pixel centre whose depth is read, yet catches a 1 cm finger.
    depth_abs_tol: float = 0.005
    depth_rel_tol: float = 0.01

    def __post_init__(self) -> None:
        if self.geometry not in GEOMETRIES:
            raise ValueError(f"sim tracker: geometry must be one of {GEOMETRIES}, got {self.geometry!r}")


@dataclass
class SceneFrames:
    """Per-frame poses (and, for the "pixel" geometry, depth) of one episode and view, computed once."""

    body_pos: np.ndarray  # (T, nbody, 3)
    body_rot: np.ndarray  # (T, nbody, 3, 3)
    extrinsics: np.ndarray  # (T, 4, 4) camera-to-world
    intrinsics: np.ndarray  # (3, 3)
    depth: np.ndarray | None = None  # (T, H, W) float32 metres


def render_frames(scene: Scene, view: str, states: np.ndarray, with_depth: bool = True) -> SceneFrames:
    depth, pos, rot, ext = [], [], [], []
    for state in states:
        scene.set_state(state)
        if with_depth:
            depth.append(scene.render_depth(view))
        p, r = scene.body_poses()
        pos.append(p)
        rot.append(r)
        ext.append(scene.camera_extrinsics(view))
    return SceneFrames(
        np.stack(pos),
        np.stack(rot),
        np.stack(ext),
        scene.camera_intrinsics(view),
        np.stack(depth) if with_depth else None,
    )


def lift_queries(
    scene: Scene, view: str, states: np.ndarray, frames: SceneFrames, queries: np.ndarray, geometry: str = "ray"
) -> tuple[np.ndarray, np.ndarray]:
    """Attach each query (N, 3) to a body: returns body ids (N,) and body-frame points (N, 3)."""
    H, W = scene.height, scene.width
    bodies = np.zeros(len(queries), dtype=np.int64)
    local = np.zeros((len(queries), 3))
    for t in np.unique(queries[:, 0]).astype(int):
        idx = np.flatnonzero(queries[:, 0] == t)
        scene.set_state(states[t])
        uv = queries[idx, 1:] * [W, H]  # (n, 2) pixels
        if geometry == "ray":
            z, body = _surface_by_rays(scene, view, frames, t, uv)
        else:
            z, body = _surface_by_pixels(scene, view, frames, t, uv)
        body[body < 0] = WORLD_BODY  # nothing there: the far background does not move
        world = unproject(uv, z, frames.intrinsics, frames.extrinsics[t])  # (n, 3)
        offset = world - frames.body_pos[t][body]
        local[idx] = np.einsum("nji,nj->ni", frames.body_rot[t][body], offset)  # R^T (p - x)
        bodies[idx] = body
    return bodies, local


def _surface_by_rays(
    scene: Scene, view: str, frames: SceneFrames, t: int, uv: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Depth (n,) and body (n,) of the surface at each sub-pixel position (n, 2), by ray casts."""
    pose = frames.extrinsics[t]
    directions = unproject(uv, np.ones(len(uv)), frames.intrinsics, pose) - pose[:3, 3]  # (n, 3), depth 1
    dist, body = scene.cast_rays(view, directions)  # in units of depth along the optical axis
    return np.where(np.isfinite(dist), dist, scene.clip_depths()[1]), body


def _surface_by_pixels(
    scene: Scene, view: str, frames: SceneFrames, t: int, uv: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Depth (n,) and body (n,) of the pixel that contains each position (n, 2), from the renders."""
    H, W = scene.height, scene.width
    seg = scene.render_segmentation(view)  # (H, W) body ids
    px = np.clip(np.floor(uv).astype(int), 0, [W - 1, H - 1])
    return frames.depth[t][px[:, 1], px[:, 0]], seg[px[:, 1], px[:, 0]].astype(np.int64)


def move_and_project(
    frames: SceneFrames, bodies: np.ndarray, local: np.ndarray, height: int, width: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Pixels (T, N, 2), depth along the optical axis (T, N), inside the image (T, N) and world points (T, N, 3)."""
    rot = frames.body_rot[:, bodies]  # (T, N, 3, 3)
    world = np.einsum("tnij,nj->tni", rot, local) + frames.body_pos[:, bodies]  # (T, N, 3)
    T = len(world)
    uv, z = np.empty((T, len(bodies), 2)), np.empty((T, len(bodies)))
    for t in range(T):
        uv[t], z[t] = project(world[t], frames.intrinsics, frames.extrinsics[t])
    # The border counts as inside (with round-off slack: a query at y = 0 comes back at -1e-15).
    inside = (z > 0) & np.all((uv >= -1e-6) & (uv <= np.array([width, height]) + 1e-6), axis=-1)
    return uv, z, inside, world


def visible_by_rays(
    scene: Scene, view: str, states: np.ndarray, frames: SceneFrames, world: np.ndarray, inside: np.ndarray
) -> np.ndarray:
    """(T, N): nothing the render shows lies between the camera and the point, checked by a ray cast
    to the point's own position at every frame where it projects into the image."""
    vis = np.zeros(inside.shape, dtype=bool)
    for t in range(len(world)):
        idx = np.flatnonzero(inside[t])
        if idx.size:
            scene.set_state(states[t])
            dist, _ = scene.cast_rays(view, world[t, idx] - frames.extrinsics[t][:3, 3])  # 1 = at the point
            vis[t, idx] = dist >= 1.0 - RAY_SLACK
    return vis


def visible_by_depth(
    frames: SceneFrames, uv: np.ndarray, z: np.ndarray, inside: np.ndarray, params: SimTrackerParams
) -> np.ndarray:
    """(T, N): the point is not behind the deepest of the (up to) four rendered pixel centres around
    it, so a point on a slanted surface or right at an edge is not hidden by its own neighbourhood."""
    T, H, W = frames.depth.shape
    x0 = np.clip(np.floor(uv[..., 0] - 0.5).astype(int), 0, W - 1)  # (T, N)
    y0 = np.clip(np.floor(uv[..., 1] - 0.5).astype(int), 0, H - 1)
    x1, y1 = np.minimum(x0 + 1, W - 1), np.minimum(y0 + 1, H - 1)
    d, frame = frames.depth, np.arange(T)[:, None]
    surface = np.maximum.reduce([d[frame, y0, x0], d[frame, y0, x1], d[frame, y1, x0], d[frame, y1, x1]])
    tol = params.depth_abs_tol + params.depth_rel_tol * np.abs(z)
    return inside & (z - surface <= tol)


def hold_behind_camera(uv: np.ndarray, z: np.ndarray) -> np.ndarray:
    """A point behind the camera (the wrist camera turns away) has no meaningful projection: it
    keeps its last position in front of the camera (or its first, before it ever was)."""
    uv, in_front = uv.copy(), z > 1e-3
    for t in range(1, len(uv)):
        uv[t] = np.where(in_front[t][:, None], uv[t], uv[t - 1])
        in_front[t] |= in_front[t - 1]
    for t in range(len(uv) - 2, -1, -1):
        uv[t] = np.where(in_front[t][:, None], uv[t], uv[t + 1])
        in_front[t] |= in_front[t + 1]
    return uv


def track_in_scene(
    scene: Scene,
    view: str,
    states: np.ndarray,
    queries: np.ndarray,
    params: SimTrackerParams | None = None,
    frames: SceneFrames | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Exact tracks (T, N, 2) normalized float32 and visibility (T, N) bool in any `Scene`."""
    params = params or SimTrackerParams()
    by_rays = params.geometry == "ray"
    if by_rays and not hasattr(scene, "cast_rays"):
        raise TypeError(f"{type(scene).__name__} cannot cast rays: track it with geometry='pixel'")
    if frames is None or (frames.depth is None and not by_rays):
        frames = render_frames(scene, view, states, with_depth=not by_rays)
    bodies, local = lift_queries(scene, view, states, frames, queries, params.geometry)
    uv, z, inside, world = move_and_project(frames, bodies, local, scene.height, scene.width)
    if by_rays:
        vis = visible_by_rays(scene, view, states, frames, world, inside & (z >= scene.clip_depths()[0]))
    else:
        vis = visible_by_depth(frames, uv, z, inside, params)
    tracks = (hold_behind_camera(uv, z) / [scene.width, scene.height]).astype(np.float32)
    return tracks, vis


@register_tracker("sim")
class SimTracker(Tracker):
    """Ground-truth tracks for episodes collected in simulation (needs their stored state)."""

    def __init__(self, geometry: str = "ray", depth_abs_tol: float = 0.005, depth_rel_tol: float = 0.01) -> None:
        self.params_ = SimTrackerParams(geometry, depth_abs_tol, depth_rel_tol)
        self._envs: dict[tuple, Any] = {}  # rebuilt scenes, reused across episodes of a task
        self._frames: dict[str, tuple[Any, SceneFrames]] = {}  # view -> (episode, its poses): the last episode only
        self._loaded: dict[tuple, Any] = {}  # the episode each rebuilt scene currently holds

    def params(self) -> dict[str, Any]:
        return asdict(self.params_)

    @classmethod
    def recorded_params(cls, params: dict[str, Any]) -> dict[str, Any]:
        """Sidecars written before `geometry` existed were made with the "pixel" geometry."""
        return {"geometry": "pixel", **params}

    def _scene_for(self, context: TrackContext) -> Any:
        from anytraj.envs.factory import env_from_episode

        episode = context.episode
        if episode is None or episode.states is None or "simulator" not in episode.sim_attrs:
            raise ValueError(
                f"{context.source or 'video'}: the sim tracker needs the stored simulator state "
                "(states and sim/, as `anytraj collect` or `import-libero` write); this video has none — "
                "use --tracker lk"
            )
        attrs, size = episode.sim_attrs, episode.obs[f"{context.view}_rgb"].shape[1:3]
        key = (attrs.get("simulator"), episode.task, size, attrs.get("cameras"))
        if key not in self._envs:
            self._envs[key] = env_from_episode(episode)
        elif self._loaded.get(key) is not episode:  # the paper's two tracking passes share one reset
            self._envs[key].load_episode(episode)
        self._loaded[key] = episode
        return self._envs[key]

    def track(
        self, video: np.ndarray, queries: np.ndarray, context: TrackContext | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        context = context or TrackContext()
        video, queries = check_track_inputs(video, queries, context.source)
        if context.episode is None:
            raise ValueError(
                f"{context.source or 'video'}: the sim tracker needs the episode's stored simulator state; "
                "pass TrackContext(episode=..., view=...) or use --tracker lk for plain videos"
            )
        states = context.episode.states
        if states is None or len(states) != len(video):
            found = "no states" if states is None else f"{len(states)} states"
            raise ValueError(f"{context.source}: video has {len(video)} frames but the episode has {found}")
        env = self._scene_for(context)
        width = len(env.get_state())  # the rebuilt model's state size
        if states.ndim != 2 or states.shape[1] != width:
            raise ValueError(
                f"{context.source}: states: expected (T, {width}) simulator states for this scene's model, "
                f"found {tuple(states.shape)}"
            )
        if (env.height, env.width) != video.shape[1:3]:
            raise ValueError(
                f"{context.source}: video is {video.shape[1:3]}, the scene renders {(env.height, env.width)}"
            )
        # The paper's two tracking passes share one episode's poses (and renders): keyed by the episode
        # object itself, not its name, so that two episodes never share them.
        cached = self._frames.get(context.view)
        if cached is None or cached[0] is not context.episode:
            self._frames = {v: c for v, c in self._frames.items() if c[0] is context.episode}
            frames = render_frames(env, context.view, states, self.params_.geometry == "pixel")
            self._frames[context.view] = (context.episode, frames)
        return track_in_scene(env, context.view, states, queries, self.params_, self._frames[context.view][1])
