"""Which points to track: the paper's sampling for training data and the policy's fixed grid.

Training data (ATM paper, section 3.1, "Self-supervised Track Annotation"): with a static camera
most randomly placed points lie on the background and carry no motion, so

1. pick a random frame t and track an n x n grid of points placed on it over the whole video;
2. drop the points whose position variance over time is below a threshold (static background);
3. resample the points to track around the survivors, with Gaussian noise, and track them.

The policy instead uses one fixed grid of 32 points (paper, section 3.2), so that it never needs
future frames to choose its points.

All points are normalized (x, y) in [0, 1]; queries are (t, x, y) with t a frame index.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from anytraj.tracking.base import TrackContext, Tracker


def grid_queries(n: int, t: int, margin: float = 0.0) -> np.ndarray:
    """An n x n grid at frame t -> (n * n, 3) queries (t, x, y), row by row (y outer, x inner).

    The points are the centres of n x n equal cells tiling [margin, 1 - margin]^2: the same
    convention as pixel centres, so n = W with margin 0 lands exactly on W x W pixel centres,
    and no point sits on the image border.
    """
    if n < 1:
        raise ValueError(f"grid size must be >= 1, got {n}")
    if not 0.0 <= margin < 0.5:
        raise ValueError(f"margin must be in [0, 0.5), got {margin}")
    centres = margin + (1.0 - 2.0 * margin) * (np.arange(n) + 0.5) / n  # (n,)
    y, x = np.meshgrid(centres, centres, indexing="ij")  # (n, n) each
    return np.stack([np.full(n * n, float(t)), x.ravel(), y.ravel()], axis=1)


def fixed_policy_grid(num_points: int = 32) -> np.ndarray:
    """The policy's fixed query points -> (num_points, 2) normalized (x, y), row by row.

    For num_points = 2 k^2 (32 -> k = 4): the "black squares" of a 2k x 2k checkerboard of cell
    centres, i.e. a k x k grid and the same grid shifted by half its spacing diagonally. This is
    the official ATM code's "double grid" (two offset 4 x 4 grids) made symmetric: 8 distinct x
    and 8 distinct y values, each point 1/16 of the image from the border at the least. A
    perfect square num_points = n^2 gives the plain n x n cell-centred grid.
    """
    k = math.isqrt(num_points // 2)
    if num_points > 0 and 2 * k * k == num_points:
        side = 2 * k
        centres = (np.arange(side) + 0.5) / side  # (2k,)
        rows, cols = np.meshgrid(np.arange(side), np.arange(side), indexing="ij")
        black = ((rows + cols) % 2 == 0).ravel()  # (4k^2,) half of the cells
        points = np.stack([centres[cols.ravel()], centres[rows.ravel()]], axis=1)
        return points[black]
    n = math.isqrt(num_points)
    if num_points > 0 and n * n == num_points:
        return grid_queries(n, 0)[:, 1:]
    raise ValueError(f"num_points must be 2 k^2 (8, 18, 32, 50, ...) or a square, got {num_points}")


def motion_variance(tracks: np.ndarray, vis: np.ndarray) -> np.ndarray:
    """(T, N, 2) tracks, (T, N) vis -> (N,) var(x) + var(y) over each point's visible frames.

    Points seen in fewer than 2 frames get 0: nothing shows that they move.
    """
    weights = np.asarray(vis, dtype=np.float64)[..., None]  # (T, N, 1)
    tracks = np.asarray(tracks, dtype=np.float64)
    count = weights.sum(axis=0)  # (N, 1)
    safe = np.maximum(count, 1.0)
    mean = (tracks * weights).sum(axis=0) / safe  # (N, 2)
    var = (np.square(tracks - mean) * weights).sum(axis=0) / safe  # (N, 2)
    return np.where(count[:, 0] >= 2, var.sum(axis=1), 0.0)


def filter_static(tracks: np.ndarray, vis: np.ndarray, threshold: float) -> np.ndarray:
    """(N,) bool: True for the points that move (motion variance above `threshold`)."""
    return motion_variance(tracks, vis) > threshold


def resample_around(points: np.ndarray, num: int, noise_std: float, rng: np.random.Generator, t: int) -> np.ndarray:
    """`num` queries (t, x, y) around (M, 2) points -> (num, 3).

    Every point is used equally often (within one: point i gets copies i, i + M, ...), as in
    the official ATM code, then moved by Gaussian noise of `noise_std` (normalized units) and
    clipped into the image.
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    if len(points) == 0:
        raise ValueError("resample_around needs at least one point")
    centres = points[np.arange(num) % len(points)]  # (num, 2)
    xy = np.clip(centres + rng.normal(0.0, noise_std, size=centres.shape), 0.0, 1.0)
    return np.concatenate([np.full((num, 1), float(t)), xy], axis=1)


@dataclass
class SamplingConfig:
    """Point sampling for track annotation (paper 3.1). Defaults are for 128 px videos."""

    # 20 x 20 = 400 grid points, 6.4 px apart at 128 px: an object 13 px across still gets
    # about 4 of them, so small moving objects survive the filter.
    grid_size: int = 20
    # Normalized units squared. The official ATM code keeps points with var > 10 px^2 at
    # 128 px (LIBERO), i.e. 10 / 128^2 = 6.1e-4: std > 3.2 px, e.g. moving uniformly along a
    # line of at least 11 px (var = length^2 / 12), 9% of the image, over the episode.
    # Tracker jitter on static points (~0.02 px with Lucas-Kanade) is far below it.
    variance_threshold: float = 6e-4
    # Points tracked per episode and view after resampling; the track transformer draws its
    # 32 per sample from these. 400 points x 100 frames is 0.36 MB (float32 tracks + bool
    # visibility) per episode and view.
    num_points: int = 400
    # Normalized units: 0.02 = 2.6 px at 128 px. The official code's 5 % of the image (6.4 px)
    # scatters most points off thin robot links into static background: measured with the sim
    # tracker on mw3 agentview episodes, the share of resampled points that move > 2 px was
    # 37 % at 0.05, 54 % at 0.03, 67 % at 0.02 and 81 % at 0.01. 0.02 keeps two thirds on moving
    # parts while still spreading them beyond the grid positions.
    noise_std: float = 0.02
    seed: int = 0  # used when sample_and_track gets no rng


@dataclass
class SampledTracks:
    """What `sample_and_track` produced, including the intermediate steps (for figures)."""

    tracks: np.ndarray  # (T, K, 2) tracks of the resampled points
    vis: np.ndarray  # (T, K) bool
    queries: np.ndarray  # (K, 3) the resampled queries (t, x, y)
    query_frame: int  # the random frame t all queries lie on
    grid_queries: np.ndarray  # (n * n, 3) the initial grid
    grid_tracks: np.ndarray  # (T, n * n, 2)
    grid_vis: np.ndarray  # (T, n * n) bool
    kept: np.ndarray  # (n * n,) bool, grid points that moved
    fell_back: bool  # True when no grid point moved and the whole grid was resampled
    config: dict[str, Any]


def sample_and_track(
    tracker: Tracker,
    video: np.ndarray,
    context: TrackContext | None = None,
    cfg: SamplingConfig | None = None,
    rng: np.random.Generator | None = None,
) -> SampledTracks:
    """Grid at a random frame -> track -> drop static points -> resample around the rest -> track.

    `video` is (T, H, W, 3) uint8. When no grid point moves (an episode where nothing happens
    in this view), the points are resampled around the whole grid instead and `fell_back` is
    set, so every episode still yields `cfg.num_points` tracks.
    """
    cfg = cfg or SamplingConfig()
    rng = rng if rng is not None else np.random.default_rng(cfg.seed)
    t = int(rng.integers(len(video)))
    grid = grid_queries(cfg.grid_size, t)  # (n * n, 3)
    grid_tracks, grid_vis = tracker.track(video, grid, context)
    kept = filter_static(grid_tracks, grid_vis, cfg.variance_threshold)  # (n * n,)
    fell_back = not kept.any()
    survivors = grid[:, 1:] if fell_back else grid[kept, 1:]  # (M, 2) positions at frame t
    queries = resample_around(survivors, cfg.num_points, cfg.noise_std, rng, t)
    tracks, vis = tracker.track(video, queries, context)
    return SampledTracks(
        tracks=tracks,
        vis=vis,
        queries=queries,
        query_frame=t,
        grid_queries=grid,
        grid_tracks=grid_tracks,
        grid_vis=grid_vis,
        kept=kept,
        fell_back=fell_back,
        config=asdict(cfg),
    )
