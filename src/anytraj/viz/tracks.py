"""Point-track overlays on videos, mp4 writing, and the paper's point-filtering figure.

Marker conventions: one colour per point (the `hsv` colormap spread over the points, fixed for a
given number of points), a fading tail over the point's last positions, a filled circle where the
point is visible and a hollow circle where it is not. Frames are upscaled with nearest-neighbour
first so that 128 px videos stay sharp and markers can be placed at sub-pixel positions.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import cv2
import imageio.v2 as imageio
import matplotlib
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from anytraj.atomic import atomic_file

_SHIFT = 4  # cv2 fixed-point bits: coordinates drawn at 1/16 px
_ONE = 1 << _SHIFT


def point_colors(n: int) -> np.ndarray:
    """(n, 3) uint8 RGB, one per point, spread over matplotlib's `hsv` colormap."""
    rgba = matplotlib.colormaps["hsv"](np.linspace(0.0, 1.0, n, endpoint=False))  # (n, 4)
    return (rgba[:, :3] * 255).round().astype(np.uint8)


def overlay_tracks(
    video: np.ndarray,
    tracks: np.ndarray,
    vis: np.ndarray,
    tail: int = 8,
    scale: int = 4,
    colors: np.ndarray | None = None,
) -> np.ndarray:
    """Draw tracks on a video.

    Args:
        video: (T, H, W, 3) uint8 RGB.
        tracks: (T, N, 2) normalized (x, y); vis: (T, N) bool.
        tail: how many past positions the fading tail reaches back (0: no tail); segments are
            drawn between consecutive positions where the point is visible at both.
        scale: integer upscaling factor (nearest-neighbour).
        colors: (N, 3) uint8 RGB; default `point_colors(N)`.

    Returns: (T, H * scale, W * scale, 3) uint8.
    """
    video, points, vis, colors = _prepare(video, tracks, vis, scale, colors)
    radius, thickness = _marker_size(scale)
    out = np.empty((len(video), video.shape[1] * scale, video.shape[2] * scale, 3), dtype=np.uint8)
    for t, frame in enumerate(video):
        canvas = _upscale(frame, scale)
        for age in range(min(tail, t), 0, -1):  # oldest segment first, so newer ones lie on top
            s = t - age + 1  # the segment from position s - 1 to s
            both = vis[s - 1] & vis[s]
            if not both.any():
                continue
            layer = canvas.copy()
            for i in np.flatnonzero(both):
                cv2.line(layer, _pt(points[s - 1, i]), _pt(points[s, i]), colors[i], thickness, cv2.LINE_AA, _SHIFT)
            alpha = 1.0 - (age - 1) / tail  # 1 for the newest segment, 1 / tail for the oldest
            canvas = cv2.addWeighted(layer, alpha, canvas, 1.0 - alpha, 0.0)
        for i in range(points.shape[1]):
            _circle(canvas, points[t, i], radius, colors[i], filled=bool(vis[t, i]), thickness=thickness)
        out[t] = canvas
    return out


def overlay_compare(
    video: np.ndarray,
    pred_tracks: np.ndarray,
    true_tracks: np.ndarray,
    vis: np.ndarray,
    scale: int = 4,
    colors: np.ndarray | None = None,
) -> np.ndarray:
    """Predicted vs true tracks: a hollow square at the true position, a filled circle at the
    prediction, a thin line between them (the error). Only where `vis` (the ground truth's
    visibility, (T, N) bool) is True: elsewhere there is no true position to compare with.

    Shapes as in `overlay_tracks`; returns (T, H * scale, W * scale, 3) uint8.
    """
    video, pred, vis, colors = _prepare(video, pred_tracks, vis, scale, colors)
    true = _to_drawing_coords(np.asarray(true_tracks), video.shape[1:3], scale)
    if true.shape != pred.shape:
        raise ValueError(f"pred_tracks and true_tracks differ in shape: {pred.shape} vs {true.shape}")
    radius, thickness = _marker_size(scale)
    half = radius * _ONE
    out = np.empty((len(video), video.shape[1] * scale, video.shape[2] * scale, 3), dtype=np.uint8)
    for t, frame in enumerate(video):
        canvas = _upscale(frame, scale)
        for i in np.flatnonzero(vis[t]):
            color = colors[i]
            cv2.line(canvas, _pt(true[t, i]), _pt(pred[t, i]), color, 1, cv2.LINE_AA, _SHIFT)
            x, y = _pt(true[t, i])
            corners = (x - half, y - half), (x + half, y + half)
            cv2.rectangle(canvas, *corners, color, thickness, cv2.LINE_AA, _SHIFT)
            _circle(canvas, pred[t, i], max(1, radius - 1), color, filled=True, thickness=thickness)
        out[t] = canvas
    return out


def write_video(frames: np.ndarray | Iterable[np.ndarray], path: str | Path, fps: int = 10) -> Path:
    """Write (T, H, W, 3) uint8 RGB frames to an H.264 mp4 (yuv420p, plays everywhere).

    Odd frame sizes are padded by one edge pixel (yuv420p needs even sizes). The video is
    written to a temporary file next to `path` and renamed into place once complete.
    """
    path = Path(path)
    with atomic_file(path, keep_suffix=True) as tmp:  # the .mp4 suffix kept: ffmpeg picks the container from it
        # quality 7 = crf 15 for libx264: thin track lines survive the compression.
        writer = imageio.get_writer(
            tmp,
            format="FFMPEG",
            mode="I",
            fps=fps,
            codec="libx264",
            pixelformat="yuv420p",
            quality=7,
            macro_block_size=2,
        )
        try:
            count = 0
            for frame in frames:
                frame = np.asarray(frame)
                if frame.ndim != 3 or frame.shape[-1] != 3 or frame.dtype != np.uint8:
                    raise ValueError(f"frames must be (H, W, 3) uint8, got {frame.shape} {frame.dtype}")
                pad = ((0, frame.shape[0] % 2), (0, frame.shape[1] % 2), (0, 0))
                writer.append_data(np.pad(frame, pad, mode="edge"))
                count += 1
            if count == 0:
                raise ValueError("write_video got no frames")
        finally:
            writer.close()
    return path


def filtering_figure(
    frame: np.ndarray,
    grid_points: np.ndarray,
    kept: np.ndarray,
    resampled: np.ndarray,
    path: str | Path,
) -> Path:
    """The paper's point-filtering figure as a PNG, three panels on one frame (H, W, 3) uint8:
    the sampled grid (M, 2), the points kept by the variance filter (`kept`, (M,) bool; the
    dropped ones as faint crosses), and the points resampled around them (K, 2). Points are
    normalized (x, y). Written to a temporary file, then renamed into place.
    """
    grid_points, resampled = np.asarray(grid_points), np.asarray(resampled)
    kept = np.asarray(kept, dtype=bool)
    if kept.shape != (len(grid_points),):
        raise ValueError(f"kept must be ({len(grid_points)},) bool, got {kept.shape}")
    fig = Figure(figsize=(12, 4.4), dpi=100)
    FigureCanvasAgg(fig)  # the Agg canvas: no display, no pyplot state
    axes = fig.subplots(1, 3)
    panels = [
        (f"sampled grid ({len(grid_points)} points)", grid_points, None),
        (f"kept after variance filter ({kept.sum()}/{len(kept)})", grid_points[kept], grid_points[~kept]),
        (f"resampled around them ({len(resampled)} points)", resampled, None),
    ]
    for ax, (title, points, dropped) in zip(axes, panels, strict=True):
        ax.imshow(frame, extent=(0.0, 1.0, 1.0, 0.0), interpolation="nearest")  # normalized axes
        if dropped is not None and len(dropped):
            ax.scatter(dropped[:, 0], dropped[:, 1], s=10, c="0.7", marker="x", linewidths=0.8)
        ax.scatter(points[:, 0], points[:, 1], s=14, c="#ff3b30", edgecolors="white", linewidths=0.5)
        ax.set(title=title, xlim=(0.0, 1.0), ylim=(1.0, 0.0), xticks=[], yticks=[])
    fig.tight_layout()
    with atomic_file(path) as tmp:
        fig.savefig(tmp, format="png")
    return Path(path)


def _prepare(
    video: np.ndarray, tracks: np.ndarray, vis: np.ndarray, scale: int, colors: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[tuple[int, int, int]]]:
    """Validate, convert tracks to cv2 fixed-point coordinates of the upscaled frames, pick colours."""
    video, tracks, vis = np.asarray(video), np.asarray(tracks), np.asarray(vis, dtype=bool)
    if video.ndim != 4 or video.shape[-1] != 3 or video.dtype != np.uint8:
        raise ValueError(f"video must be (T, H, W, 3) uint8, got {video.shape} {video.dtype}")
    T, H, W, _ = video.shape
    if tracks.ndim != 3 or tracks.shape[0] != T or tracks.shape[-1] != 2:
        raise ValueError(f"tracks must be (T={T}, N, 2), got {tracks.shape}")
    if vis.shape != tracks.shape[:2]:
        raise ValueError(f"vis must be {tracks.shape[:2]}, got {vis.shape}")
    if int(scale) != scale or scale < 1:
        raise ValueError(f"scale must be a positive integer, got {scale}")
    N = tracks.shape[1]
    colors = point_colors(N) if colors is None else np.asarray(colors, dtype=np.uint8)
    if colors.shape != (N, 3):
        raise ValueError(f"colors must be (N={N}, 3) uint8, got {colors.shape}")
    points = _to_drawing_coords(tracks, (H, W), scale)
    return video, points, vis, [tuple(int(c) for c in rgb) for rgb in colors]


def _upscale(frame: np.ndarray, scale: int) -> np.ndarray:
    """(H, W, 3) -> (H * scale, W * scale, 3), nearest-neighbour (a new array)."""
    return frame.repeat(scale, axis=0).repeat(scale, axis=1)


def _to_drawing_coords(tracks: np.ndarray, size: tuple[int, int], scale: int) -> np.ndarray:
    """(T, N, 2) normalized -> (T, N, 2) int cv2 fixed-point pixel coordinates of the upscaled
    frame (cv2 puts pixel centres at integers, hence the - 0.5)."""
    H, W = size
    px = np.asarray(tracks, dtype=np.float64) * np.array([W * scale, H * scale]) - 0.5
    px = np.nan_to_num(px, nan=-1e4)  # NaN positions are drawn off-image
    return np.round(np.clip(px, -1e4, 1e4) * _ONE).astype(np.int64)


def _marker_size(scale: int) -> tuple[int, int]:
    """(radius, line thickness) in upscaled pixels: about 1.25 source pixels across."""
    return max(2, round(1.25 * scale)), max(1, scale // 2)


def _pt(point: np.ndarray) -> tuple[int, int]:
    return int(point[0]), int(point[1])


def _circle(
    canvas: np.ndarray,
    centre: np.ndarray,
    radius: int,
    color: tuple[int, int, int],
    filled: bool,
    thickness: int,
) -> None:
    """A filled disc (visible) or a ring (not visible) of `radius` pixels, in place."""
    line = cv2.FILLED if filled else thickness
    cv2.circle(canvas, _pt(centre), radius * _ONE, color, line, cv2.LINE_AA, _SHIFT)


def episode_track_video(
    dataset: str | Path,
    episode: str | int,
    view: str,
    out: str | Path,
    tracks: str | Path | None = None,
    max_points: int = 64,
    tail: int = 8,
    fps: int = 10,
) -> tuple[Path, Path, int]:
    """`anytraj viz tracks`: an episode's annotated tracks drawn on its video (at most `max_points`, a
    fixed random subset), plus the point-filtering figure of its query frame next to it
    (`<out>.filtering.png`). Returns (video, figure, query frame)."""
    from anytraj.data.format import Dataset
    from anytraj.data.tracks_sidecar import TrackSidecar, sidecar_path

    with Dataset(dataset) as ds:
        demo = ds.resolve_name(str(episode))
        frames = ds.episode(demo, keys=[f"{view}_rgb"]).obs[f"{view}_rgb"]  # (T, H, W, 3)
        with TrackSidecar(tracks or sidecar_path(dataset), ds) as sidecar:  # checked against the dataset
            points, vis = sidecar.tracks(demo, view)  # (T, N, 2), (T, N)
            grid, kept, queries, query_frame = sidecar.sampling(demo, view)
    keep = np.random.default_rng(0).permutation(points.shape[1])[:max_points]
    video = write_video(overlay_tracks(frames, points[:, keep], vis[:, keep], tail=tail), out, fps=fps)
    figure = Path(out).with_suffix(".filtering.png")
    filtering_figure(frames[query_frame], grid[:, 1:], kept, queries[:, 1:], figure)
    return Path(video), figure, query_frame


def rollout_frame(image: np.ndarray, tracks: np.ndarray | None = None) -> np.ndarray:
    """A rollout video frame: the first view (S, S, 3) upscaled 4x; with predicted tracks (V, K, horizon, 2) in
    [0, 1], the first view's grid points and each one's predicted future as a polyline drawn on it."""
    if tracks is None:
        return np.ascontiguousarray(image.repeat(4, axis=0).repeat(4, axis=1))  # the same 4x upscale
    future = tracks[0].transpose(1, 0, 2)  # (horizon, K, 2)
    canvas = overlay_tracks(image[None], future[:1], np.ones((1, future.shape[1]), bool), tail=0)[0]
    size = np.array(canvas.shape[1::-1])
    for k, color in enumerate(point_colors(len(tracks[0]))):
        cv2.polylines(
            canvas, [(tracks[0][k] * size).astype(np.int32)], False, tuple(int(c) for c in color), 1, cv2.LINE_AA
        )
    return canvas
