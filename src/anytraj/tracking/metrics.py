"""TAP-Vid point-tracking metrics (Doersch et al. 2022, "TAP-Vid: A Benchmark for Tracking Any
Point in a Video", `compute_tapvid_metrics`), against ground-truth tracks.

- occlusion_accuracy: fraction of evaluated point-frames whose predicted visibility is right;
- pts_within_{1,2,4,8,16}: among point-frames visible in the ground truth, the fraction whose
  predicted position lies strictly within the threshold (pixels at 256 x 256);
  average_pts_within_thresh (delta_avg) is their mean;
- jaccard_{1,...,16}: true positives / (true positives + false positives + false negatives),
  where a true positive is visible in both and within the threshold, and a false positive is
  predicted visible but either occluded in the ground truth or too far; average_jaccard is
  their mean.

As in TAP-Vid, positions are compared after rescaling the image to 256 x 256 pixels (with
normalized coordinates that is x * 256, y * 256), and each point's query frame is excluded
(its position is given, not predicted). Query mode "strided" evaluates every other frame (our
trackers track forward and backward from the query frame); "first" only the frames after it.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

THRESHOLDS_PX = (1, 2, 4, 8, 16)  # at 256 x 256
EVAL_SIZE = 256
QUERY_MODES = ("strided", "first")


def tap_metrics(
    pred_tracks: np.ndarray,
    pred_vis: np.ndarray,
    gt_tracks: np.ndarray,
    gt_vis: np.ndarray,
    image_size: tuple[int, int] | None = None,
    query_frames: np.ndarray | None = None,
    query_mode: str = "strided",
) -> dict[str, float]:
    """TAP-Vid metrics for one video.

    Args:
        pred_tracks, gt_tracks: (T, N, 2) normalized (x, y).
        pred_vis, gt_vis: (T, N) bool.
        image_size: (H, W) of the video. Optional: the 256 px rescaling needs only normalized
            coordinates; when given, `median_error_px` (native pixels, visible point-frames)
            is added.
        query_frames: (N,) each point's query frame; None = each point's first frame visible
            in the ground truth (the TAP-Vid "first" sampling).
        query_mode: "strided" (all frames but the query frame) or "first" (frames after it).

    Returns: the metrics as floats (NaN where a ratio has no denominator, e.g. no visible
        evaluated point-frame), plus `num_point_frames` evaluated (the weight in `aggregate`).
    """
    pred_tracks = np.asarray(pred_tracks, dtype=np.float64)
    gt_tracks = np.asarray(gt_tracks, dtype=np.float64)
    pred_vis, gt_vis = np.asarray(pred_vis, dtype=bool), np.asarray(gt_vis, dtype=bool)
    if pred_tracks.ndim != 3 or pred_tracks.shape[-1] != 2 or pred_tracks.shape != gt_tracks.shape:
        raise ValueError(f"tracks must both be (T, N, 2), got {pred_tracks.shape} and {gt_tracks.shape}")
    T, N, _ = gt_tracks.shape
    if pred_vis.shape != (T, N) or gt_vis.shape != (T, N):
        raise ValueError(f"visibility must be (T, N) = {(T, N)}, got {pred_vis.shape} and {gt_vis.shape}")
    if query_mode not in QUERY_MODES:
        raise ValueError(f"query_mode must be one of {QUERY_MODES}, got {query_mode!r}")

    if query_frames is None:
        query_frames = np.argmax(gt_vis, axis=0)  # first visible frame (0 if never visible)
    query_frames = np.asarray(query_frames).astype(int)
    if query_frames.shape != (N,) or np.any((query_frames < 0) | (query_frames >= T)):
        raise ValueError(f"query_frames must be (N,) = ({N},) frame indices in [0, {T - 1}]")

    frames, query_row = np.arange(T)[:, None], query_frames[None, :]  # (T, 1), (1, N)
    evaluated = frames != query_row if query_mode == "strided" else frames > query_row  # (T, N)

    # Squared distance in pixels of a 256 x 256 image: (T, N)
    sq_dist = np.sum(np.square((pred_tracks - gt_tracks) * EVAL_SIZE), axis=-1)
    visible = gt_vis & evaluated  # (T, N) the point-frames positions are scored on
    num_eval, num_visible = int(evaluated.sum()), int(visible.sum())

    metrics: dict[str, float] = {"occlusion_accuracy": _ratio(np.sum((pred_vis == gt_vis) & evaluated), num_eval)}
    within_fracs, jaccards = [], []
    for thresh in THRESHOLDS_PX:
        within = sq_dist < thresh**2  # (T, N)
        correct = within & visible
        true_pos = np.sum(correct & pred_vis)
        # Predicted visible but occluded in the ground truth, or visible but too far.
        false_pos = np.sum(pred_vis & evaluated & (~gt_vis | ~within))
        within_fracs.append(_ratio(correct.sum(), num_visible))
        jaccards.append(_ratio(true_pos, num_visible + false_pos))  # gt positives = TP + FN
        metrics[f"pts_within_{thresh}"] = within_fracs[-1]
        metrics[f"jaccard_{thresh}"] = jaccards[-1]
    metrics["average_pts_within_thresh"] = float(np.mean(within_fracs))
    metrics["average_jaccard"] = float(np.mean(jaccards))
    if image_size is not None:
        H, W = image_size
        err_px = np.linalg.norm((pred_tracks - gt_tracks) * np.array([W, H]), axis=-1)  # (T, N)
        metrics["median_error_px"] = float(np.median(err_px[visible])) if num_visible else np.nan
    metrics["num_point_frames"] = float(num_eval)
    return metrics


def aggregate(results: Sequence[dict[str, float]]) -> dict[str, float]:
    """Combine per-episode `tap_metrics` results, weighting each by its evaluated point-frames.

    (TAP-Vid itself averages per video with equal weights; weighting by point-frames keeps a
    short episode with few points from counting as much as a long one.) Episodes where a
    metric is NaN are left out of that metric's mean; `median_error_px` becomes the weighted
    mean of the episodes' medians.
    """
    if not results:
        raise ValueError("aggregate needs at least one result")
    weights = np.array([r["num_point_frames"] for r in results], dtype=np.float64)
    combined: dict[str, float] = {}
    for key in results[0]:
        if key == "num_point_frames":
            continue
        values = np.array([r[key] for r in results], dtype=np.float64)
        keep = ~np.isnan(values) & (weights > 0)
        combined[key] = float(np.average(values[keep], weights=weights[keep])) if keep.any() else np.nan
    combined["num_point_frames"] = float(weights.sum())
    return combined


def _ratio(numerator: float, denominator: float) -> float:
    return float(numerator) / float(denominator) if denominator > 0 else float("nan")
