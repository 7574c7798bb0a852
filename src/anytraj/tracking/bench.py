"""`anytraj bench tracking`: score trackers against exact simulator tracks, and time them."""

from __future__ import annotations

import dataclasses
import os
import platform
import time
from dataclasses import asdict
from datetime import date
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from anytraj.atomic import write_text_atomic
from anytraj.data.format import Dataset
from anytraj.tracking.base import TrackContext
from anytraj.tracking.metrics import aggregate, tap_metrics
from anytraj.tracking.registry import TRACKERS, make_tracker
from anytraj.tracking.sampling import SamplingConfig, grid_queries, sample_and_track

MOVING_PX = 2.0  # a point "moves" when its ground-truth track leaves a 2 px radius


def _cotracker_available() -> bool:
    try:
        import cotracker  # noqa: F401
    except ImportError:
        return False
    import os

    return bool(os.environ.get("ANYTRAJ_COTRACKER_CHECKPOINT"))


def bench_tracking(
    dataset: str | Path, episodes: int = 10, grid: int = 16, views: list[str] | None = None, progress: bool = True
) -> dict:
    """Run `sim` (ground truth: exact ray casts), its earlier "pixel" geometry and every other available
    tracker on a grid of queries at frame 0 of the first `episodes` episodes (spread over tasks) of
    `dataset`; time them, the paper's 2-pass annotation with both sim geometries, and plain RGB
    rendering of the same frames."""
    names = ["sim (pixel)", "lk"] + (["cotracker"] if _cotracker_available() else [])
    trackers = {"sim": make_tracker("sim"), "sim (pixel)": make_tracker("sim", geometry="pixel")}
    trackers |= {n: make_tracker(n) for n in names if n not in trackers}
    annotators = {"sim": make_tracker("sim"), "sim (pixel)": make_tracker("sim", geometry="pixel")}
    seconds = dict.fromkeys(trackers, 0.0)
    point_frames = dict.fromkeys(trackers, 0)
    annotate_seconds, annotate_point_frames = dict.fromkeys(annotators, 0.0), dict.fromkeys(annotators, 0)
    render_seconds, frames = 0.0, 0
    results: dict[str, dict[str, list]] = {n: {} for n in names}  # tracker -> "view / subset" -> per-episode metrics
    with Dataset(dataset) as ds:
        views = views or ds.views()
        by_task: dict[str, list[str]] = {}
        for demo in ds.demo_names:
            by_task.setdefault(str(ds.attrs(demo)["task"]), []).append(demo)
        # Round-robin over tasks so a small benchmark still covers every task.
        chosen = [d for group in zip(*by_task.values(), strict=False) for d in group][:episodes]
        for index, demo in enumerate(tqdm(chosen, desc="bench tracking", unit="ep", disable=not progress)):
            episode = ds.episode(demo)
            for view_index, view in enumerate(views):
                video = episode.obs[f"{view}_rgb"]
                queries = grid_queries(grid, 0)
                context = TrackContext(view=view, episode=episode, source=f"{ds.path} {demo} {view}")
                out = {}
                for name, tracker in trackers.items():
                    _warm_up(tracker, video, episode, view)
                    start = time.perf_counter()
                    out[name] = tracker.track(video, queries, context)
                    seconds[name] += time.perf_counter() - start
                    point_frames[name] += len(queries) * len(video)
                for name, tracker in annotators.items():
                    rng = np.random.default_rng([index, view_index])  # the same sampling for both geometries
                    _warm_up(tracker, video, episode, view)
                    start = time.perf_counter()
                    sampled = sample_and_track(tracker, video, context, SamplingConfig(), rng)
                    annotate_seconds[name] += time.perf_counter() - start
                    annotate_point_frames[name] += (len(sampled.grid_queries) + len(sampled.queries)) * len(video)
                scene = annotators["sim"]._scene_for(context)
                start = time.perf_counter()
                for state in episode.states:
                    scene.set_state(state)
                    scene.render(view)
                render_seconds += time.perf_counter() - start
                frames += len(video)
                gt_tracks, gt_vis = out["sim"]
                H, W = video.shape[1:3]
                motion = np.linalg.norm((gt_tracks - gt_tracks[:1]) * [W, H], axis=-1).max(axis=0)  # (N,) px
                moving = motion > MOVING_PX
                q_frames = queries[:, 0].astype(int)
                for name in names:
                    pred, pred_vis = out[name]
                    per_subset = {"all points": np.ones_like(moving), "moving points": moving}
                    for subset, keep in per_subset.items():
                        if keep.any():
                            m = tap_metrics(
                                pred[:, keep],
                                pred_vis[:, keep],
                                gt_tracks[:, keep],
                                gt_vis[:, keep],
                                (H, W),
                                q_frames[keep],
                            )
                            results[name].setdefault(f"{view}, {subset}", []).append(m)
        image_size = ds.episode(chosen[0], keys=[f"{views[0]}_rgb"]).obs[f"{views[0]}_rgb"].shape[1:3]
    render_rate = frames / render_seconds
    annotation = {
        n: {
            "point_frames_per_s": annotate_point_frames[n] / annotate_seconds[n],
            "frames_per_s": frames / annotate_seconds[n],
            "render_ratio": (frames / annotate_seconds[n]) / render_rate,
        }
        for n in annotators
    }
    return {
        "dataset": str(dataset),
        "episodes": len(chosen),
        "views": views,
        "grid": grid,
        "image_size": list(image_size),
        "metrics": {n: {k: aggregate(v) for k, v in r.items() if v} for n, r in results.items()},
        "throughput": {n: point_frames[n] / seconds[n] for n in trackers},
        "annotation": annotation,
        "render_frames_per_s": render_rate,
        "sampling": asdict(SamplingConfig()),
        "trackers": {n: t.params() for n, t in trackers.items()},
        "registered": sorted(TRACKERS),
        "machine": f"{platform.machine()}, {_cpus()} cores",
    }


def _warm_up(tracker: Any, video: np.ndarray, episode: Any, view: str) -> None:
    """Build the tracker's scene for this task outside the timed call (two frames, one point)."""
    short = dataclasses.replace(episode, states=None if episode.states is None else episode.states[:2])
    tracker.track(video[:2], grid_queries(1, 0), TrackContext(view=view, episode=short, source="warm-up"))


def _cpus() -> int:
    import os

    return os.cpu_count() or 1


def write_tracking_report(result: dict, out: Path, command: str) -> str:
    keys = [
        ("average_pts_within_thresh", "δ_avg"),
        ("pts_within_1", "<1 px"),
        ("pts_within_4", "<4 px"),
        ("occlusion_accuracy", "OA"),
        ("average_jaccard", "AJ"),
        ("median_error_px", "median err (px, native)"),
    ]
    lines = [
        "# Tracker accuracy against exact simulator tracks",
        "",
        f"Command: `{command}`  ",
        f"Date: {date.today().isoformat()}  ",
        f"Load average (1 min) when the report was written: {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores "
        "(other jobs on the machine slow the throughput numbers).  ",
        f"Machine: {result['machine']}  ",
        f"Data: {result['dataset']}, {result['episodes']} episodes (round-robin over tasks), views "
        f"{', '.join(result['views'])}, {result['image_size'][0]}x{result['image_size'][1]} px; queries: a "
        f"{result['grid']}x{result['grid']} grid at frame 0, tracked over the whole episode.",
        "",
        "Ground truth is the `sim` tracker (exact geometry and visibility from the stored MuJoCo state, by ray "
        "casts); `sim (pixel)` is its earlier geometry (the rendered depth and body of the pixel containing a query, "
        "a depth test on the 4 pixel centres around a point), which made the committed benchmark tracks. "
        "TAP-Vid metrics: positions rescaled to 256x256, thresholds 1/2/4/8/16 px, query frame excluded. "
        f"'moving' keeps the points whose true track leaves a {MOVING_PX:g} px radius (static background is "
        "trivially right for any tracker).",
        "",
        "| tracker | view, points | " + " | ".join(label for _, label in keys) + " |",
        "|---|---|" + "---:|" * len(keys),
    ]
    for name, subsets in result["metrics"].items():
        for subset, m in subsets.items():
            cells = " | ".join(f"{m.get(k, float('nan')):.3f}" for k, _ in keys)
            lines.append(f"| {name} | {subset} | {cells} |")
    lines += ["", "Throughput on the grid (point-frames per second, one process):", ""]
    lines += ["| tracker | point-frames/s |", "|---|---:|"]
    for name, rate in result["throughput"].items():
        lines.append(f"| {name} | {rate:,.0f} |")
    sampling = result["sampling"]
    lines += [
        "",
        f"Annotation as `anytraj annotate` does it (the paper's 2-pass sampling: a {sampling['grid_size']}x"
        f"{sampling['grid_size']} grid at a random frame, then {sampling['num_points']} points resampled around "
        "the moving ones), every frame of both passes; 'x render' is annotated frames per second over plain "
        f"RGB renders per second of the same frames ({result['render_frames_per_s']:,.0f} frames/s, "
        "measured in the same run):",
        "",
        "| sim geometry | point-frames/s | frames/s | x render |",
        "|---|---:|---:|---:|",
    ]
    for name, row in result["annotation"].items():
        lines.append(
            f"| {name} | {row['point_frames_per_s']:,.0f} | {row['frames_per_s']:,.1f} | {row['render_ratio']:.2f} |"
        )
    if "cotracker" not in result["throughput"]:
        lines += [
            "",
            "`cotracker` was not measured: the package and a local checkpoint are not available on this machine.",
        ]
    lines += ["", "Tracker parameters: " + ", ".join(f"`{n}` {p}" for n, p in result["trackers"].items()), ""]
    text = "\n".join(lines)
    write_text_atomic(out, text)
    return text
