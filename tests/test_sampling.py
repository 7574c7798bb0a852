"""Point sampling (paper 3.1): grids, the variance filter, resampling, and the whole pipeline with
the real Lucas-Kanade tracker on a synthetic video (a textured square moving over a static
textured background)."""

from __future__ import annotations

import numpy as np
import pytest

from anytraj.tracking.lk import LucasKanadeTracker
from anytraj.tracking.sampling import (
    SampledTracks,
    SamplingConfig,
    filter_static,
    fixed_policy_grid,
    grid_queries,
    motion_variance,
    resample_around,
    sample_and_track,
)
from synthetic_video import moving_square_video as synthetic_video

SIZE, T = 128, 24
START, VEL, SQUARE = np.array([24.0, 30.0]), np.array([0.75, 0.5]), 40  # px, px / frame, px


def moving_square_video(seed: int = 0) -> np.ndarray:
    """(T, 128, 128, 3) uint8; the same construction as in test_lk.py, without sensor noise."""
    return synthetic_video(START, VEL, T, seed)


def on_square(xy: np.ndarray, t: int, inset_px: float = 0.0) -> np.ndarray:
    """(M,) bool: normalized points lying on the square at frame t, at least `inset_px` inside."""
    lo = (START + VEL * t + inset_px) / SIZE
    hi = (START + VEL * t + SQUARE - inset_px) / SIZE
    return np.all((xy >= lo) & (xy <= hi), axis=1)


def test_grid_queries_shape_and_range():
    q = grid_queries(5, t=7)
    assert q.shape == (25, 3)
    assert np.all(q[:, 0] == 7)
    np.testing.assert_allclose(np.unique(q[:, 1]), (np.arange(5) + 0.5) / 5)  # cell centres
    np.testing.assert_allclose(q[:5, 2], 0.1)  # row by row: the first row has y = 0.1
    q = grid_queries(4, t=0, margin=0.1)
    assert q[:, 1:].min() == pytest.approx(0.2) and q[:, 1:].max() == pytest.approx(0.8)
    # n = W lands on pixel centres (i + 0.5) / W.
    np.testing.assert_allclose(np.unique(grid_queries(128, 0)[:, 1]) * 128 - 0.5, np.arange(128))
    with pytest.raises(ValueError, match="margin"):
        grid_queries(4, 0, margin=0.5)


def test_fixed_policy_grid_is_a_checkerboard_of_32_points():
    g = fixed_policy_grid()
    assert g.shape == (32, 2)
    np.testing.assert_array_equal(g, fixed_policy_grid(32))  # deterministic
    assert len(np.unique(g, axis=0)) == 32
    centres = (np.arange(8) + 0.5) / 8
    np.testing.assert_allclose(np.unique(g[:, 0]), centres)  # 8 distinct x and y values
    np.testing.assert_allclose(np.unique(g[:, 1]), centres)
    cells = np.round(g * 8 - 0.5).astype(int)
    assert np.all(cells.sum(axis=1) % 2 == 0)  # the "black squares"
    assert fixed_policy_grid(16).shape == (16, 2)  # a square count gives a plain grid
    with pytest.raises(ValueError, match="num_points"):
        fixed_policy_grid(30)


def test_variance_filter_keeps_moving_points_and_drops_static_ones():
    rng = np.random.default_rng(0)
    t = np.linspace(0, 1, 50)[:, None]  # (T, 1)
    static = 0.5 + rng.normal(0, 0.5 / 128, (50, 3, 2))  # jitter of half a pixel at 128 px
    moving = np.stack([0.2 + 0.3 * t, 0.4 + 0.1 * t], axis=-1).repeat(2, axis=1)  # 38 px path
    tracks = np.concatenate([static, moving], axis=1)  # (50, 5, 2)
    vis = np.ones((50, 5), dtype=bool)
    var = motion_variance(tracks, vis)
    np.testing.assert_allclose(var[3], (0.3**2 + 0.1**2) * np.var(t), rtol=1e-9)
    keep = filter_static(tracks, vis, SamplingConfig().variance_threshold)
    np.testing.assert_array_equal(keep, [False, False, False, True, True])


def test_variance_uses_visible_frames_only():
    tracks = np.zeros((10, 3, 2))
    tracks[5:, :, 0] = 1.0  # every point jumps half way
    vis = np.ones((10, 3), dtype=bool)
    vis[5:, 1] = False  # point 1 is not seen after the jump
    vis[:, 2] = np.arange(10) == 7  # point 2 is seen in one frame only
    np.testing.assert_allclose(motion_variance(tracks, vis), [0.25, 0.0, 0.0])


def test_resample_stays_in_the_image_and_is_deterministic():
    points = np.array([[0.02, 0.5], [0.98, 0.98], [0.5, 0.5]])
    q1 = resample_around(points, 100, 0.05, np.random.default_rng(3), t=4)
    q2 = resample_around(points, 100, 0.05, np.random.default_rng(3), t=4)
    assert q1.shape == (100, 3)
    np.testing.assert_array_equal(q1, q2)
    assert np.all(q1[:, 0] == 4)
    assert np.all((q1[:, 1:] >= 0) & (q1[:, 1:] <= 1))
    # Each point is used equally often: copy i stays near points[i % 3].
    near = np.linalg.norm(q1[:, 1:] - points[np.arange(100) % 3], axis=1)
    assert np.median(near) < 0.1
    assert not np.array_equal(q1, resample_around(points, 100, 0.05, np.random.default_rng(4), t=4))
    with pytest.raises(ValueError, match="at least one point"):
        resample_around(np.zeros((0, 2)), 10, 0.05, np.random.default_rng(0), t=0)


@pytest.fixture(scope="module")
def sampled() -> SampledTracks:
    cfg = SamplingConfig(grid_size=12, num_points=60, noise_std=0.02)
    return sample_and_track(LucasKanadeTracker(), moving_square_video(), cfg=cfg, rng=np.random.default_rng(0))


def test_sample_and_track_keeps_points_on_the_moving_square(sampled):
    t = sampled.query_frame
    grid_xy = sampled.grid_queries[:, 1:]
    assert sampled.grid_tracks.shape == (T, 144, 2) and sampled.kept.shape == (144,)
    assert not sampled.fell_back
    # Every grid point well inside the square moves and is kept. Background points are
    # dropped, except those within a few pixels of the square's edges: their LK window is
    # mostly square, so LK drags them along (measured here: 5 kept, all within 3 px).
    inside = on_square(grid_xy, t, inset_px=8)
    assert inside.sum() >= 9
    assert sampled.kept[inside].all()
    assert not sampled.kept[~on_square(grid_xy, t, inset_px=-8)].any()
    # The resampled queries cluster on and around the square, all at the same frame.
    assert sampled.queries.shape == (60, 3) and np.all(sampled.queries[:, 0] == t)
    assert on_square(sampled.queries[:, 1:], t, inset_px=-8).mean() > 0.95
    assert sampled.tracks.shape == (T, 60, 2) and sampled.vis.shape == (T, 60)
    assert sampled.config["num_points"] == 60 and sampled.config["grid_size"] == 12


def test_sample_and_track_is_deterministic_for_a_seed(sampled):
    cfg = SamplingConfig(**sampled.config)
    again = sample_and_track(LucasKanadeTracker(), moving_square_video(), cfg=cfg, rng=np.random.default_rng(0))
    np.testing.assert_array_equal(again.queries, sampled.queries)
    np.testing.assert_array_equal(again.tracks, sampled.tracks)


def test_sample_and_track_falls_back_to_the_grid_when_nothing_moves():
    still = np.repeat(moving_square_video()[:1], 8, axis=0)
    cfg = SamplingConfig(grid_size=4, num_points=20)
    out = sample_and_track(LucasKanadeTracker(), still, cfg=cfg)  # rng from cfg.seed
    assert out.fell_back and not out.kept.any()
    assert out.queries.shape == (20, 3) and out.tracks.shape == (8, 20, 2)
