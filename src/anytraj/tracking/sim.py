"""Exact point tracks from the simulator's own geometry (the `sim` tracker).

For each query pixel at its query frame: restore that frame's state, read the rendered depth
and the body the pixel shows (segmentation), lift the pixel to 3-D and express it in that
body's frame. At every frame: move the point with its body's pose, project it with that
frame's camera, and call it visible when it lies in the image and no rendered surface is in
front of it (projected depth within a tolerance of the rendered depth). Static background
points sit on the world body and stay put under a fixed camera.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, Protocol

import numpy as np

from anytraj.envs.camera import project, unproject
from anytraj.tracking.base import TrackContext, Tracker, check_track_inputs, register_tracker

WORLD_BODY = 0


class Scene(Protocol):
    """What the tracker needs of a simulator (`envs.mujoco_views.MujocoViews` provides it)."""

    height: int
    width: int

    def set_state(self, state: np.ndarray) -> None: ...
    def render_depth(self, view: str) -> np.ndarray: ...
    def render_segmentation(self, view: str) -> np.ndarray: ...
    def camera_intrinsics(self, view: str) -> np.ndarray: ...
    def camera_extrinsics(self, view: str) -> np.ndarray: ...
    def body_poses(self) -> tuple[np.ndarray, np.ndarray]: ...


@dataclass
class SimTrackerParams:
    # A point counts as occluded when a rendered surface lies more than this far in front of
    # it: 5 mm plus 1 % of its depth absorbs depth-buffer precision and the half-pixel offset
    # between a point and the pixel centre whose depth is read, yet catches a 1 cm finger.
    depth_abs_tol: float = 0.005
    depth_rel_tol: float = 0.01


@dataclass
class SceneFrames:
    """Per-frame renders and poses of one episode and view, computed once and reused."""

    depth: np.ndarray  # (T, H, W) float32 metres
    body_pos: np.ndarray  # (T, nbody, 3)
    body_rot: np.ndarray  # (T, nbody, 3, 3)
    extrinsics: np.ndarray  # (T, 4, 4) camera-to-world
    intrinsics: np.ndarray  # (3, 3)


def render_frames(scene: Scene, view: str, states: np.ndarray) -> SceneFrames:
    depth, pos, rot, ext = [], [], [], []
    for state in states:
        scene.set_state(state)
        depth.append(scene.render_depth(view))
        p, r = scene.body_poses()
        pos.append(p)
        rot.append(r)
        ext.append(scene.camera_extrinsics(view))
    return SceneFrames(np.stack(depth), np.stack(pos), np.stack(rot), np.stack(ext), scene.camera_intrinsics(view))


def lift_queries(
    scene: Scene, view: str, states: np.ndarray, frames: SceneFrames, queries: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Attach each query (N, 3) to a body: returns body ids (N,) and body-frame points (N, 3)."""
    H, W = scene.height, scene.width
    bodies = np.zeros(len(queries), dtype=np.int64)
    local = np.zeros((len(queries), 3))
    for t in np.unique(queries[:, 0]).astype(int):
        idx = np.flatnonzero(queries[:, 0] == t)
        scene.set_state(states[t])
        seg = scene.render_segmentation(view)  # (H, W) body ids
        uv = queries[idx, 1:] * [W, H]  # (n, 2) pixels
        px = np.clip(np.floor(uv).astype(int), 0, [W - 1, H - 1])
        z = frames.depth[t][px[:, 1], px[:, 0]]
        body = seg[px[:, 1], px[:, 0]]
        body[body < 0] = WORLD_BODY  # nothing rendered there: the far background does not move
        world = unproject(uv, z, frames.intrinsics, frames.extrinsics[t])  # (n, 3)
        offset = world - frames.body_pos[t][body]
        local[idx] = np.einsum("nji,nj->ni", frames.body_rot[t][body], offset)  # R^T (p - x)
        bodies[idx] = body
    return bodies, local


def move_and_project(
    frames: SceneFrames, bodies: np.ndarray, local: np.ndarray, params: SimTrackerParams
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Tracks (T, N, 2) in pixels, visibility (T, N), world points (T, N, 3)."""
    T, H, W = frames.depth.shape
    rot = frames.body_rot[:, bodies]  # (T, N, 3, 3)
    world = np.einsum("tnij,nj->tni", rot, local) + frames.body_pos[:, bodies]  # (T, N, 3)
    uv = np.empty((T, len(bodies), 2))
    vis = np.zeros((T, len(bodies)), dtype=bool)
    in_front = np.zeros((T, len(bodies)), dtype=bool)
    for t in range(T):
        uv[t], z = project(world[t], frames.intrinsics, frames.extrinsics[t])
        in_front[t] = z > 1e-3
        # The border counts as inside (with round-off slack: a query at y = 0 comes back at -1e-15).
        inside = (z > 0) & np.all((uv[t] >= -1e-6) & (uv[t] <= np.array([W, H]) + 1e-6), axis=1)
        # The deepest of the (up to) four pixel centres around the point: a point on a
        # slanted surface or right at an edge is not hidden by its own neighbourhood.
        x0 = np.clip(np.floor(uv[t, :, 0] - 0.5).astype(int), 0, W - 1)
        y0 = np.clip(np.floor(uv[t, :, 1] - 0.5).astype(int), 0, H - 1)
        x1, y1 = np.minimum(x0 + 1, W - 1), np.minimum(y0 + 1, H - 1)
        d = frames.depth[t]
        surface = np.maximum.reduce([d[y0, x0], d[y0, x1], d[y1, x0], d[y1, x1]])
        tol = params.depth_abs_tol + params.depth_rel_tol * np.abs(z)
        vis[t] = inside & (z - surface <= tol)
    # A point behind the camera (the wrist camera turns away) has no meaningful projection:
    # it keeps its last position in front of the camera (or its first, before it ever was).
    for t in range(1, T):
        uv[t] = np.where(in_front[t][:, None], uv[t], uv[t - 1])
        in_front[t] |= in_front[t - 1]
    for t in range(T - 2, -1, -1):
        uv[t] = np.where(in_front[t][:, None], uv[t], uv[t + 1])
        in_front[t] |= in_front[t + 1]
    return uv, vis, world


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
    frames = frames if frames is not None else render_frames(scene, view, states)
    bodies, local = lift_queries(scene, view, states, frames, queries)
    uv, vis, _ = move_and_project(frames, bodies, local, params)
    tracks = (uv / [scene.width, scene.height]).astype(np.float32)
    return tracks, vis


@register_tracker("sim")
class SimTracker(Tracker):
    """Ground-truth tracks for episodes collected in simulation (needs their stored state)."""

    def __init__(self, depth_abs_tol: float = 0.005, depth_rel_tol: float = 0.01) -> None:
        self.params_ = SimTrackerParams(depth_abs_tol, depth_rel_tol)
        self._envs: dict[tuple, Any] = {}  # rebuilt scenes, reused across episodes of a task
        self._frames: dict[tuple[str, str], SceneFrames] = {}  # last episode's renders, per view
        self._loaded: dict[tuple, Any] = {}  # the episode each rebuilt scene currently holds

    def params(self) -> dict[str, Any]:
        return asdict(self.params_)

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
        if (env.height, env.width) != video.shape[1:3]:
            raise ValueError(
                f"{context.source}: video is {video.shape[1:3]}, the scene renders {(env.height, env.width)}"
            )
        cache_key = (context.source, context.view)
        if cache_key not in self._frames:
            self._frames = {k: v for k, v in self._frames.items() if k[0] == context.source}  # keep one episode
            self._frames[cache_key] = render_frames(env, context.view, states)
        return track_in_scene(env, context.view, states, queries, self.params_, self._frames[cache_key])
