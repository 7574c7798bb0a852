"""TAP-Vid metrics on hand-made tracks whose scores are known exactly."""

from __future__ import annotations

import numpy as np
import pytest

from anytraj.tracking.metrics import THRESHOLDS_PX, aggregate, tap_metrics

T, N = 10, 6


@pytest.fixture
def gt() -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    tracks = rng.uniform(0.1, 0.9, (T, N, 2)).astype(np.float32)
    vis = rng.uniform(size=(T, N)) > 0.3
    vis[0] = True  # every point visible at its query frame 0
    return tracks, vis


def test_perfect_prediction_scores_one_everywhere(gt):
    tracks, vis = gt
    m = tap_metrics(tracks, vis, tracks, vis, image_size=(128, 128), query_frames=np.zeros(N))
    for key, value in m.items():
        if key == "median_error_px":
            assert value == 0.0
        elif key == "num_point_frames":
            assert value == (T - 1) * N  # the query frame is not evaluated
        else:
            assert value == 1.0, key


def test_known_offset_gives_the_expected_pts_within(gt):
    tracks, vis = gt
    # 3 px at 256 x 256 along x: within 4, 8, 16 px, not within 1 or 2.
    pred = tracks + np.array([3.0 / 256, 0.0], dtype=np.float32)
    m = tap_metrics(pred, vis, tracks, vis, query_frames=np.zeros(N))
    assert [m[f"pts_within_{t}"] for t in THRESHOLDS_PX] == pytest.approx([0, 0, 1, 1, 1])
    assert m["average_pts_within_thresh"] == pytest.approx(0.6)
    assert m["occlusion_accuracy"] == 1.0
    # Predicted visible but too far counts as a false positive (and the miss as a false
    # negative): jaccard = 0 / (visible + visible) at 1 and 2 px.
    assert [m[f"jaccard_{t}"] for t in THRESHOLDS_PX] == pytest.approx([0, 0, 1, 1, 1])
    assert m["average_jaccard"] == pytest.approx(0.6)


def test_offsets_are_measured_at_256_px_whatever_the_image_size(gt):
    tracks, vis = gt
    pred = tracks + np.array([0.0, 1.5 / 256], dtype=np.float32)  # 1.5 px at 256, 0.75 px at 128
    m = tap_metrics(pred, vis, tracks, vis, image_size=(128, 128), query_frames=np.zeros(N))
    assert m["pts_within_1"] == 0.0 and m["pts_within_2"] == 1.0
    assert m["median_error_px"] == pytest.approx(0.75, abs=1e-4)


def test_half_the_points_off_by_a_lot():
    tracks = np.full((T, 2, 2), 0.5, dtype=np.float32)
    vis = np.ones((T, 2), dtype=bool)
    pred = tracks.copy()
    pred[:, 1] += 0.5  # 128 px away: wrong at every threshold
    m = tap_metrics(pred, vis, tracks, vis, query_frames=np.zeros(2))
    assert m["average_pts_within_thresh"] == pytest.approx(0.5)
    # Jaccard: TP = 9, gt positives = 18, false positives = 9 (visible but far) -> 9 / 27.
    assert m["average_jaccard"] == pytest.approx(1 / 3)


def test_all_wrong_visibility_gives_zero_occlusion_accuracy(gt):
    tracks, vis = gt
    m = tap_metrics(tracks, ~vis, tracks, vis, query_frames=np.zeros(N))
    assert m["occlusion_accuracy"] == 0.0
    # Positions are right, but nothing visible is predicted visible: no true positive.
    assert m["pts_within_1"] == 1.0 and m["average_jaccard"] == 0.0


def test_query_frames_are_excluded_from_evaluation():
    tracks = np.full((T, 3, 2), 0.5, dtype=np.float32)
    vis = np.ones((T, 3), dtype=bool)
    query_frames = np.array([0, 4, 9])
    # Ruin each point's query frame only (position and visibility): scores stay perfect.
    pred, pred_vis = tracks.copy(), vis.copy()
    pred[query_frames, np.arange(3)] = 0.0
    pred_vis[query_frames, np.arange(3)] = False
    m = tap_metrics(pred, pred_vis, tracks, vis, query_frames=query_frames)
    assert m["occlusion_accuracy"] == 1.0 and m["average_jaccard"] == 1.0
    assert m["num_point_frames"] == 3 * (T - 1)
    # Ruin another frame instead and it counts.
    pred_vis[5, 0] = False
    assert tap_metrics(pred, pred_vis, tracks, vis, query_frames=query_frames)["occlusion_accuracy"] < 1.0


def test_first_mode_evaluates_only_frames_after_the_query():
    tracks = np.full((T, 2, 2), 0.5, dtype=np.float32)
    vis = np.ones((T, 2), dtype=bool)
    pred = tracks.copy()
    pred[:4] = 0.0  # wrong before frame 4
    m = tap_metrics(pred, vis, tracks, vis, query_frames=np.array([3, 3]), query_mode="first")
    assert m["num_point_frames"] == 2 * (T - 4)
    assert m["average_pts_within_thresh"] == 1.0
    strided = tap_metrics(pred, vis, tracks, vis, query_frames=np.array([3, 3]))
    assert strided["average_pts_within_thresh"] == pytest.approx(6 / 9)


def test_default_query_frame_is_the_first_visible_frame():
    tracks = np.full((T, 1, 2), 0.5, dtype=np.float32)
    vis = np.ones((T, 1), dtype=bool)
    vis[:3] = False
    m = tap_metrics(tracks, vis, tracks, vis)
    assert m["num_point_frames"] == T - 1  # frame 3 left out


def test_aggregate_weights_by_evaluated_point_frames(gt):
    tracks, vis = gt
    perfect = tap_metrics(tracks, vis, tracks, vis, query_frames=np.zeros(N))
    small = tap_metrics(tracks[:, :2], ~vis[:, :2], tracks[:, :2], vis[:, :2], query_frames=np.zeros(2))
    combined = aggregate([perfect, small])
    w = perfect["num_point_frames"], small["num_point_frames"]
    assert combined["num_point_frames"] == sum(w)
    assert combined["occlusion_accuracy"] == pytest.approx(w[0] / sum(w))


def test_bad_shapes_raise(gt):
    tracks, vis = gt
    with pytest.raises(ValueError, match=r"\(T, N, 2\)"):
        tap_metrics(tracks[:, :, :1], vis, tracks, vis)
    with pytest.raises(ValueError, match="visibility"):
        tap_metrics(tracks, vis[:, :2], tracks, vis)
    with pytest.raises(ValueError, match="query_frames"):
        tap_metrics(tracks, vis, tracks, vis, query_frames=np.full(N, T))
