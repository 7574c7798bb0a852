"""Track-transformer training windows: shapes, padding, visibility of chosen points, aligned shift."""

from __future__ import annotations

import numpy as np

from anytraj.data.augment import color_jitter, jitter_affine, planar_float, random_shift
from anytraj.data.format import Dataset
from anytraj.data.track_windows import TrackWindowDataset, WindowConfig, window


def _embeddings(dataset: str) -> dict[str, np.ndarray]:
    with Dataset(dataset) as ds:
        instructions = {str(ds.attrs(d)["instruction"]) for d in ds.demo_names}
    return {text: np.full(8, i, dtype=np.float32) for i, text in enumerate(sorted(instructions))}


def test_window_pads_with_the_last_frame():
    tracks = 0.1 * np.arange(5, dtype=np.float32)[:, None, None].repeat(2, 2)  # (5, 1, 2)
    vis = np.ones((5, 1), dtype=bool)
    w, v = window(tracks, vis, 3, 4)
    np.testing.assert_allclose(w[:, 0, 0], [0.3, 0.4, 0.4, 0.4])
    assert v.shape == (4, 1)


def test_window_clamps_far_away_occluded_positions():
    tracks = np.array([[[0.5, 0.5]], [[7e4, -3e3]]], dtype=np.float32)  # a point behind the camera
    w, _ = window(tracks, np.array([[True], [False]]), 0, 2)
    assert w.min() >= -1.0 and w.max() <= 2.0


def test_random_shift_moves_image_and_points_together():
    rng = np.random.default_rng(0)
    for _ in range(20):
        image = np.zeros((32, 40, 3), dtype=np.float32)
        i, j = rng.integers(6, 26), rng.integers(6, 34)  # a bright pixel away from the padding
        image[i, j] = 1.0
        shifted, dx, dy = random_shift(image, 4, rng)
        point = np.array([(j + 0.5) / 40, (i + 0.5) / 32]) + [dx / 40, dy / 32]
        y, x = np.argwhere(shifted[..., 0] == 1.0)[0]
        np.testing.assert_allclose(point, [(x + 0.5) / 40, (y + 0.5) / 32])


def test_color_jitter_keeps_range_and_is_seeded():
    image = np.random.default_rng(1).uniform(size=(16, 16, 3)).astype(np.float32)
    a = color_jitter(image, np.random.default_rng(5))
    b = color_jitter(image, np.random.default_rng(5))
    np.testing.assert_array_equal(a, b)
    assert a.min() >= 0 and a.max() <= 1 and not np.allclose(a, image)


def _jitter_step_by_step(image, rng, brightness=0.2, contrast=0.2, saturation=0.2, hue=0.05):
    """ColorJitter's definition, one factor after the other (what `jitter_affine` composes into one matrix)."""
    out = image * rng.uniform(1 - brightness, 1 + brightness)
    mean = out.mean()
    out = (out - mean) * rng.uniform(1 - contrast, 1 + contrast) + mean
    gray = out @ np.array([0.299, 0.587, 0.114], dtype=out.dtype)
    out = (out - gray[..., None]) * rng.uniform(1 - saturation, 1 + saturation) + gray[..., None]
    angle, axis = 2 * np.pi * rng.uniform(-hue, hue), np.ones(3) / np.sqrt(3)
    cross = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    rotation = np.cos(angle) * np.eye(3) + np.sin(angle) * cross + (1 - np.cos(angle)) * np.outer(axis, axis)
    return np.clip(out @ rotation.T.astype(out.dtype), 0.0, 1.0)


def _shift_by_padding(image, pad, rng):
    """RandomShift's definition: edge-pad, then crop at a random origin."""
    H, W = image.shape[:2]
    padded = np.pad(image, ((pad, pad), (pad, pad), (0, 0)), mode="edge")
    ox, oy = (int(v) for v in rng.integers(0, 2 * pad + 1, size=2))
    return padded[oy : oy + H, ox : ox + W], pad - ox, pad - oy


def test_the_one_pass_augmentations_are_their_definitions():
    """The shift on a frame history (uint8, by indexing) is the pad-and-crop of the stacked frames, exactly; the
    jitter's composed matrix is the factors applied one after the other, to float rounding; and straight to the
    networks' (F, 3, H, W) layout."""
    frames = np.random.default_rng(0).integers(0, 256, size=(3, 20, 24, 3), dtype=np.uint8)
    for seed in range(20):
        shifted, *offsets = random_shift(frames, 4, np.random.default_rng(seed))
        stacked = frames.transpose(1, 2, 0, 3).reshape(20, 24, -1)
        reference, *reference_offsets = _shift_by_padding(stacked, 4, np.random.default_rng(seed))
        assert shifted.dtype == np.uint8 and offsets == reference_offsets
        np.testing.assert_array_equal(shifted, reference.reshape(20, 24, 3, 3).transpose(2, 0, 1, 3))

        affine = jitter_affine(frames, np.random.default_rng(seed), input_scale=1 / 255)
        expected = _jitter_step_by_step(frames.astype(np.float32) / 255.0, np.random.default_rng(seed))
        planar = planar_float(frames, affine)  # (F, 3, H, W)
        assert planar.dtype == np.float32 and planar.shape == (3, 3, 20, 24)
        np.testing.assert_allclose(planar.transpose(0, 2, 3, 1), expected, atol=1e-6)
        assert np.abs(expected - frames / 255.0).max() > 0.01  # the jitter did change the frames
    unjittered = planar_float(frames)  # no affine: exactly the / 255 of before, in the networks' layout
    np.testing.assert_array_equal(
        unjittered, np.ascontiguousarray((frames.astype(np.float32) / 255.0).transpose(0, 3, 1, 2))
    )


def test_samples_hold_visible_points_and_are_reproducible(tiny_dataset, tiny_tracks):
    with Dataset(tiny_dataset) as ds:
        demos = ds.demo_names
        total = sum(ds.length(d) for d in demos)
    data = TrackWindowDataset(tiny_dataset, demos, _embeddings(tiny_dataset), WindowConfig(num_points=16, augment=True))
    assert len(data) == 2 * total  # every frame of both views
    item = data[5]
    assert item["image"].shape == (3, 64, 64) and item["image"].min() >= 0 and item["image"].max() <= 1
    assert item["tracks"].shape == (16, 16, 2) and item["vis"].shape == (16, 16)
    assert item["vis"][:, 0].all(), "every chosen point is visible at the query frame"
    again = data[5]
    for key in item:
        assert (item[key] == again[key]).all()
    data.set_epoch(1)
    assert not (data[5]["tracks"] == item["tracks"]).all(), "a new epoch draws new points and shifts"


def test_unaugmented_tracks_start_at_the_annotated_positions(tiny_dataset, tiny_tracks):
    from anytraj.data.tracks_sidecar import TrackSidecar

    with Dataset(tiny_dataset) as ds:
        demo = ds.demo_names[0]
    data = TrackWindowDataset(
        tiny_dataset, [demo], _embeddings(tiny_dataset), WindowConfig(num_points=8), views=["agentview"]
    )
    with TrackSidecar(tiny_tracks) as sidecar:
        tracks, _ = sidecar.tracks(demo, "agentview")
    item = data[3]  # frame 3
    start = item["tracks"][:, 0].numpy()  # (K, 2)
    assert all(np.any(np.all(np.isclose(tracks[3], p), axis=1)) for p in start)
