"""Track overlays, mp4 writing (read back with imageio + ffmpeg) and the filtering figure."""

from __future__ import annotations

import imageio.v2 as imageio
import numpy as np
import pytest
from PIL import Image

from anytraj.viz.tracks import (
    filtering_figure,
    overlay_compare,
    overlay_tracks,
    point_colors,
    write_video,
)

T, H, W = 6, 32, 40
GRAY = 90


@pytest.fixture
def video() -> np.ndarray:
    return np.full((T, H, W, 3), GRAY, dtype=np.uint8)


def test_overlay_shape_dtype_and_colors(video):
    rng = np.random.default_rng(0)
    tracks = rng.uniform(0, 1, (T, 5, 2)).astype(np.float32)
    vis = rng.uniform(size=(T, 5)) > 0.3
    out = overlay_tracks(video, tracks, vis, tail=3, scale=4)
    assert out.shape == (T, H * 4, W * 4, 3) and out.dtype == np.uint8
    assert (out != GRAY).any()
    colors = point_colors(5)
    assert colors.shape == (5, 3) and colors.dtype == np.uint8 and len(np.unique(colors, axis=0)) == 5
    np.testing.assert_array_equal(point_colors(5), colors)  # fixed for a given count
    # The input video is left untouched.
    assert (video == GRAY).all()


def test_hollow_and_filled_markers_differ_at_the_centre(video):
    # Two points, the left one visible (filled disc), the right one not (hollow ring).
    tracks = np.broadcast_to(np.array([[0.25, 0.5], [0.75, 0.5]], dtype=np.float32), (T, 2, 2))
    vis = np.broadcast_to(np.array([True, False]), (T, 2))
    red_blue = np.array([[255, 0, 0], [0, 0, 255]], dtype=np.uint8)
    out = overlay_tracks(video, tracks, vis, tail=0, scale=4, colors=red_blue)
    cy, left, right = H * 4 // 2, W * 4 // 4, W * 4 * 3 // 4
    np.testing.assert_array_equal(out[2, cy, left], [255, 0, 0])  # filled: the point's colour
    np.testing.assert_array_equal(out[2, cy, right], [GRAY] * 3)  # hollow: the frame shows through
    ring = out[2, cy - 12 : cy + 12, right - 12 : right + 12]
    assert (ring[..., 2] > 200).any()  # ... inside a blue ring


def test_tails_fade_behind_a_moving_point(video):
    x = np.linspace(0.1, 0.9, T, dtype=np.float32)
    tracks = np.stack([x, np.full(T, 0.5, dtype=np.float32)], axis=-1)[:, None]  # (T, 1, 2)
    vis = np.ones((T, 1), dtype=bool)
    out = overlay_tracks(video, tracks, vis, tail=4, scale=4, colors=np.array([[255, 255, 255]], dtype=np.uint8))
    row = out[-1, H * 4 // 2].astype(int).sum(axis=-1)  # the horizontal line through the track
    xs = ((x * W * 4) - 0.5).round().astype(int)
    mid = lambda a, b: (xs[a] + xs[b]) // 2  # noqa: E731
    # Brighter towards the current position: newest segment > older segment > beyond the tail.
    assert row[mid(4, 5)] > row[mid(2, 3)] > row[mid(0, 1)] == 3 * GRAY


def test_overlay_compare_draws_both_where_visible(video):
    true = np.full((T, 1, 2), 0.5, dtype=np.float32)
    pred = true + np.array([0.2, 0.0], dtype=np.float32)
    vis = np.ones((T, 1), dtype=bool)
    vis[3] = False
    out = overlay_compare(video, pred, true, vis, scale=4)
    assert out.shape == (T, H * 4, W * 4, 3)
    cy, cx_pred = H * 4 // 2, int(0.7 * W * 4)
    assert (out[0, cy, cx_pred] != GRAY).any()  # filled circle at the prediction
    assert (out[3] == GRAY).all()  # nothing where the point is not visible


def test_bad_overlay_inputs_raise(video):
    with pytest.raises(ValueError, match="uint8"):
        overlay_tracks(video.astype(np.float32), np.zeros((T, 1, 2)), np.ones((T, 1), bool))
    with pytest.raises(ValueError, match="vis"):
        overlay_tracks(video, np.zeros((T, 1, 2)), np.ones((T, 2), bool))


def test_write_video_produces_a_readable_mp4(tmp_path):
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (7, 33, 45, 3), dtype=np.uint8)  # odd sizes get padded
    path = write_video(frames, tmp_path / "sub" / "tracks.mp4", fps=10)
    assert path.exists() and path.stat().st_size > 0
    assert not list(path.parent.glob(".*tmp*"))  # the temporary file was renamed away
    reader = imageio.get_reader(path, format="FFMPEG")
    try:
        read = [frame for frame in reader]
        assert reader.get_meta_data()["fps"] == pytest.approx(10)
    finally:
        reader.close()
    assert len(read) == 7
    assert read[0].shape == (34, 46, 3)


def test_write_video_rejects_bad_frames_and_leaves_nothing(tmp_path):
    with pytest.raises(ValueError, match="uint8"):
        write_video(np.zeros((3, 8, 8, 3), dtype=np.float32), tmp_path / "bad.mp4")
    assert list(tmp_path.iterdir()) == []


def test_filtering_figure_writes_a_png(tmp_path):
    frame = np.random.default_rng(0).integers(0, 256, (64, 64, 3), dtype=np.uint8)
    grid = np.stack(np.meshgrid(np.linspace(0.1, 0.9, 6), np.linspace(0.1, 0.9, 6)), -1).reshape(-1, 2)
    kept = grid[:, 0] > 0.5
    resampled = np.clip(grid[kept][np.arange(40) % kept.sum()] + 0.03, 0, 1)
    path = filtering_figure(frame, grid, kept, resampled, tmp_path / "filtering.png")
    with Image.open(path) as image:
        assert image.format == "PNG"
        width, height = image.size
    assert width > 2 * height  # three panels side by side
    assert [p.name for p in tmp_path.iterdir()] == ["filtering.png"]
