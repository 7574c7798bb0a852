"""`anytraj bench tracking` end to end on the tiny dataset: both sim geometries, LK, the 2-pass
annotation timing and the render rate, and the report."""

from __future__ import annotations

from anytraj.tracking.bench import bench_tracking, write_tracking_report


def test_bench_tracking_scores_and_times_every_tracker(tiny_dataset, tmp_path):
    result = bench_tracking(tiny_dataset, episodes=1, grid=4, progress=False)
    assert set(result["throughput"]) == {"sim", "sim (pixel)", "lk"}
    assert all(rate > 0 for rate in result["throughput"].values())
    # The pixel geometry scored against the exact tracks: close, not equal (silhouettes, occluder edges).
    pixel = result["metrics"]["sim (pixel)"]["agentview, all points"]
    assert 0.8 < pixel["average_pts_within_thresh"] <= 1.0
    assert set(result["annotation"]) == {"sim", "sim (pixel)"}
    for row in result["annotation"].values():
        assert row["point_frames_per_s"] > 0 and row["render_ratio"] > 0
    assert result["render_frames_per_s"] > 0
    text = write_tracking_report(result, tmp_path / "tracking.md", command="anytraj bench tracking")
    assert "| sim (pixel) | agentview, all points |" in text and "x render" in text
    assert (tmp_path / "tracking.md").read_text() == text
