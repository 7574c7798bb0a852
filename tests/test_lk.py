"""Lucas-Kanade tracker on a synthetic video with known sub-pixel motion (real OpenCV, no mocks).

The video: a smoothed-noise square moving at a constant sub-pixel velocity over a static
smoothed-noise background, rendered at 4x resolution and area-downsampled (so sub-pixel motion
is rendered exactly), plus gray-level noise. Pixel coordinates below are continuous, 0 at the
image's left/top edge, so normalized = px / 128.
"""

from __future__ import annotations

import numpy as np
import pytest

from anytraj.tracking.lk import LucasKanadeTracker
from anytraj.tracking.registry import TRACKERS
from synthetic_video import moving_square_video as synthetic_video

SIZE, T = 128, 24
START = np.array([24.0, 30.0])  # square's top-left corner at frame 0, px
VEL = np.array([0.75, 0.5])  # px / frame: sub-pixel, multiples of 1/4 (the supersampling factor)
SQUARE = 40  # px


def moving_square_video(start: np.ndarray = START, vel: np.ndarray = VEL, T: int = T, seed: int = 0) -> np.ndarray:
    """(T, 128, 128, 3) uint8: a textured square translating over a textured background, 3 gray levels of sensor noise."""
    return synthetic_video(start, vel, T, seed, sensor_noise=3.0, colored=True)


def square_points(offsets: np.ndarray, t: int, start: np.ndarray = START, vel: np.ndarray = VEL):
    """(M, 2) px points on the square, `offsets` px from its corner, at frame t."""
    return start + vel * t + offsets


def queries_at(points_px: np.ndarray, t: int) -> np.ndarray:
    return np.concatenate([np.full((len(points_px), 1), t), points_px / SIZE], axis=1)


# 7 x 7 points inside the square, at least 8 px (> half the 15 px window) from its edges.
INTERIOR = np.stack(np.meshgrid(np.linspace(8, 32, 7), np.linspace(8, 32, 7)), -1).reshape(-1, 2)


@pytest.fixture(scope="module")
def video() -> np.ndarray:
    return moving_square_video()


def errors_px(tracks: np.ndarray, offsets: np.ndarray, skip_t: int) -> np.ndarray:
    truth = np.stack([square_points(offsets, t) for t in range(T)])  # (T, M, 2)
    err = np.linalg.norm(tracks * SIZE - truth, axis=-1)  # (T, M)
    return np.delete(err, skip_t, axis=0)


@pytest.mark.parametrize("strategy", ["anchor", "chain"])
def test_tracks_moving_square_to_sub_pixel_accuracy(video, strategy):
    # Measured: anchor median 0.020 / mean 0.021 / max 0.069 px; chain 0.021 / 0.022 / 0.073 px.
    # The thresholds leave 5x margin on the median and 7x on the max.
    tracks, vis = LucasKanadeTracker(strategy=strategy).track(video, queries_at(square_points(INTERIOR, 0), 0))
    assert tracks.shape == (T, len(INTERIOR), 2) and tracks.dtype == np.float32
    assert vis.shape == (T, len(INTERIOR)) and vis.dtype == bool
    assert vis.all()
    err = errors_px(tracks, INTERIOR, skip_t=0)
    assert np.median(err) < 0.1
    assert err.max() < 0.5


def test_queries_at_a_middle_frame_are_tracked_backward_too(video):
    t_q = 12
    tracks, vis = LucasKanadeTracker().track(video, queries_at(square_points(INTERIOR, t_q), t_q))
    assert vis.all()
    err = errors_px(tracks, INTERIOR, skip_t=t_q)
    assert np.median(err[:t_q]) < 0.1  # frames before the query frame
    assert np.median(err[t_q:]) < 0.1
    np.testing.assert_allclose(tracks[t_q] * SIZE, square_points(INTERIOR, t_q), atol=1e-4)


def test_static_background_points_stay_put(video):
    # Far from the square's path (it covers x < 82, y < 82 px at most).
    points = np.array([[100.0, 10.0], [115.0, 20.0], [105.0, 110.0], [10.0, 110.0], [120.0, 60.0]])
    tracks, vis = LucasKanadeTracker().track(video, queries_at(points, 5))
    assert vis.all()
    assert np.abs(tracks * SIZE - points).max() < 0.1


def test_background_point_covered_by_the_square_is_lost_with_the_template_check(video):
    # The square's corner passes over (75, 76) px from frame 12 on (its edges reach x = 75 at
    # t = 14.7 and y = 76 at t = 12). The forward-backward check alone keeps the point until
    # frame 23 (the occluder moves coherently, so the round trip agrees); the template check
    # loses it once the square covers a good part of its window.
    point = np.array([[75.0, 76.0]])
    _, vis_fb = LucasKanadeTracker().track(video, queries_at(point, 0))
    assert vis_fb[:22, 0].all()
    tracks, vis = LucasKanadeTracker(max_template_error=6.0).track(video, queries_at(point, 0))
    assert vis[:8, 0].all()
    lost = np.flatnonzero(~vis[:, 0])[0]
    assert lost <= 14
    assert not vis[lost:, 0].any()  # once lost, lost for good, at its last good position
    np.testing.assert_array_equal(tracks[lost:, 0], np.broadcast_to(tracks[lost - 1, 0], (T - lost, 2)))
    np.testing.assert_allclose(tracks[:lost, 0] * SIZE, np.broadcast_to(point, (lost, 2)), atol=1.0)


def test_point_that_leaves_the_image_becomes_not_visible():
    start, vel = np.array([80.0, 40.0]), np.array([2.0, 0.25])
    exiting = moving_square_video(start=start, vel=vel)
    offset = np.array([[30.0, 20.0]])  # at x = 110 px at frame 0, beyond x = 128 px from frame 9
    tracks, vis = LucasKanadeTracker().track(exiting, queries_at(square_points(offset, 0, start, vel), 0))
    assert vis[:3, 0].all()
    assert not vis[9:, 0].any()
    seen = np.flatnonzero(vis[:, 0])
    truth = np.stack([square_points(offset, t, start, vel)[0] for t in seen])
    assert np.abs(tracks[seen, 0] * SIZE - truth).max() < 0.5  # accurate while visible
    last = seen[-1]
    np.testing.assert_array_equal(tracks[last + 1 :, 0], np.broadcast_to(tracks[last, 0], (T - last - 1, 2)))
    assert np.all((tracks >= 0) & (tracks <= 1))


def test_params_are_recorded():
    tracker = TRACKERS["lk"](win_size=21, fb_threshold_px=0.5)
    assert isinstance(tracker, LucasKanadeTracker) and tracker.name == "lk"
    params = tracker.params()
    assert params["win_size"] == 21 and params["max_level"] == 3 and params["fb_threshold_px"] == 0.5
    assert params["strategy"] == "anchor"


@pytest.mark.parametrize(
    ("video_fn", "queries", "message"),
    [
        (lambda v: v, np.array([[0, 1.2, 0.5]]), "outside the image"),
        (lambda v: v, np.array([[0, -0.1, 0.5]]), "outside the image"),
        (lambda v: v.astype(np.float32) / 255, np.array([[0, 0.5, 0.5]]), "uint8"),
        (lambda v: v, np.array([[0.5, 0.5]]), r"queries must be \(N, 3\)"),
        (lambda v: v, np.array([[99, 0.5, 0.5]]), "frame index"),
    ],
)
def test_bad_inputs_raise_a_clear_error(video, video_fn, queries, message):
    with pytest.raises(ValueError, match=message):
        LucasKanadeTracker().track(video_fn(video[:4]), queries)


def test_bad_constructor_arguments_raise():
    with pytest.raises(ValueError, match="strategy"):
        LucasKanadeTracker(strategy="magic")
    with pytest.raises(ValueError, match="win_size"):
        LucasKanadeTracker(win_size=14)
    with pytest.raises(ValueError, match="anchor"):
        LucasKanadeTracker(strategy="chain", max_template_error=5.0)
