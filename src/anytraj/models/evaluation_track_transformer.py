"""How well does a track transformer predict the future? `anytraj eval-tracks`.

On held-out episodes, at query frames spaced `stride` apart, K points visible at the query
frame are drawn from the ground-truth tracks; the model predicts their next H positions from the
image and the instruction alone. Errors are in pixels of the image, over visible future steps
only: ADE (mean over steps t+1..t+H-1) and FDE (the last step), against the trivial predictor
"every point stays where it is".
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from anytraj.data.format import Dataset
from anytraj.data.track_windows import choose_points, window
from anytraj.data.tracks_sidecar import TrackSidecar, sidecar_path

MOVING_PX = 1.0  # a point whose true 16-step track leaves this radius counts as moving


@dataclass
class TrackErrors:
    ade_px: float
    fde_px: float
    stay_ade_px: float
    stay_fde_px: float
    windows: int

    def as_dict(self) -> dict[str, float]:
        return dict(self.__dict__)


def displacement_errors(
    pred: np.ndarray, true: np.ndarray, vis: np.ndarray, size: tuple[int, int]
) -> tuple[float, float, int, int]:
    """Sums of per-step pixel errors over visible future steps (B, K, H, 2) -> (ade_sum, fde_sum, ade_n, fde_n)."""
    H_img, W_img = size
    err = np.linalg.norm((pred - true) * [W_img, H_img], axis=-1)[..., 1:]  # (B, K, H-1): step t itself is given
    v = vis[..., 1:]
    return float(err[v].sum()), float(err[..., -1][v[..., -1]].sum()), int(v.sum()), int(v[..., -1].sum())


@torch.no_grad()
def evaluate_track_model(
    model: torch.nn.Module,
    dataset: str | Path,
    demos: list[str],
    text_embeddings: dict[str, np.ndarray],
    views: list[str],
    num_points: int = 32,
    stride: int = 4,
    seed: int = 0,
    batch_size: int = 64,
    tracks: str | Path | None = None,
    progress: bool = True,
) -> dict[str, dict[str, float]]:
    """Per-task and overall ("all") TrackErrors as dicts."""
    model.eval()
    horizon = model.config.horizon
    rng = np.random.default_rng(seed)
    # Per task (and "all"): [model ADE sum, model FDE sum, ADE count, FDE count, stay ADE sum, stay FDE sum, windows]
    sums: dict[str, np.ndarray] = defaultdict(lambda: np.zeros(7))
    with Dataset(dataset) as ds, TrackSidecar(tracks or sidecar_path(dataset), ds) as sidecar:
        for demo in tqdm(demos, desc="eval tracks", unit="ep", disable=not progress):
            task = str(ds.attrs(demo)["task"])
            text = np.asarray(text_embeddings[str(ds.attrs(demo)["instruction"])], dtype=np.float32)
            for view in views:
                frames = ds.episode(demo, keys=[f"{view}_rgb"]).obs[f"{view}_rgb"]  # (T, H, W, 3)
                all_tracks, all_vis = sidecar.tracks(demo, view)
                starts = list(range(0, len(frames) - 1, stride))
                for b in range(0, len(starts), batch_size):
                    chunk = starts[b : b + batch_size]
                    images, queries, trues, viss = [], [], [], []
                    for t in chunk:
                        tr, vi = window(all_tracks, all_vis, t, horizon)  # (H, N, 2), (H, N)
                        idx = choose_points(vi[0], num_points, rng)
                        trues.append(tr[:, idx].transpose(1, 0, 2))
                        viss.append(vi[:, idx].T)
                        queries.append(tr[0, idx])
                        images.append(frames[t])
                    image = torch.from_numpy(np.stack(images)).permute(0, 3, 1, 2).float() / 255.0
                    pred = model.predict(
                        image, torch.from_numpy(np.stack([text] * len(chunk))), torch.from_numpy(np.stack(queries))
                    )
                    pred = pred.float().numpy()  # (B, K, H, 2)
                    true, vis = np.stack(trues), np.stack(viss)
                    stay = np.repeat(true[:, :, :1], horizon, axis=2)
                    a = displacement_errors(pred, true, vis, frames.shape[1:3])
                    s = displacement_errors(stay, true, vis, frames.shape[1:3])
                    for key in (task, f"all ({view})", "all"):
                        sums[key] += [a[0], a[1], a[2], a[3], s[0], s[1], len(chunk)]
                    # Moving vs static points (true track leaves a 1 px radius or not): a model can
                    # look good on average while adding spurious motion to points that stay put.
                    size = np.array(frames.shape[2:0:-1])  # (W, H)
                    moving = np.linalg.norm((true - true[:, :, :1]) * size, axis=-1).max(axis=2) > MOVING_PX  # (B, K)
                    for name, keep in (("moving", moving), ("static", ~moving)):
                        kept_vis = vis & keep[..., None]
                        a = displacement_errors(pred, true, kept_vis, frames.shape[1:3])
                        s = displacement_errors(stay, true, kept_vis, frames.shape[1:3])
                        sums[f"{view}, {name} points"] += [a[0], a[1], a[2], a[3], s[0], s[1], len(chunk)]
    if demos and sums["all"][2] == 0:
        where = tracks or sidecar_path(dataset)
        raise ValueError(
            f"{where}: vis: no visible future position in any window of {len(demos)} episodes; nothing to score"
        )
    results = {}
    for key, v in sums.items():
        results[key] = TrackErrors(
            ade_px=v[0] / max(v[2], 1),
            fde_px=v[1] / max(v[3], 1),
            stay_ade_px=v[4] / max(v[2], 1),
            stay_fde_px=v[5] / max(v[3], 1),
            windows=int(v[6]),
        ).as_dict()

    def order(key: str) -> tuple:
        return (key.startswith("all") or "points" in key, "points" in key, key == "all", key)

    return dict(sorted(results.items(), key=lambda kv: order(kv[0])))


def format_track_errors(results: dict[str, dict[str, float]]) -> str:
    lines = [
        f"{'task':28s} {'windows':>8s} {'ADE px':>8s} {'stay ADE':>9s} {'FDE px':>8s} {'stay FDE':>9s}",
    ]
    for task, r in results.items():
        lines.append(
            f"{task:28s} {r['windows']:8d} {r['ade_px']:8.2f} {r['stay_ade_px']:9.2f} {r['fde_px']:8.2f} {r['stay_fde_px']:9.2f}"
        )
    return "\n".join(lines)


def evaluate_checkpoint(
    checkpoint: str | Path,
    dataset: str | Path,
    split: str = "valid",
    stride: int = 4,
    views: list[str] | None = None,
    max_episodes: int | None = None,
    seed: int = 0,
    progress: bool = True,
) -> dict[str, Any]:
    """A trained track transformer's errors on a split of `dataset`, as `eval-tracks` and the benchmark
    report them: {"checkpoint", "split", "episodes", "views", "results": evaluate_track_model(...)}."""
    from anytraj.data.splits import split_demos
    from anytraj.models.training_track_transformer import load_track_transformer
    from anytraj.text.encoder import TextEncoderConfig, embed_instructions

    model, meta = load_track_transformer(checkpoint)
    views = views or meta["dataset"]["views"]
    with Dataset(dataset) as ds, TrackSidecar(sidecar_path(dataset), ds) as sidecar:
        demos = split_demos(ds, split)[:max_episodes]
        instructions = sorted({str(ds.attrs(d)["instruction"]) for d in demos})
        unknown = [v for v in views if v not in sidecar.views]
        if unknown:
            raise ValueError(f"--views: {sidecar.path} holds no tracks for {unknown}; it has {sidecar.views}")
        sidecar.check_values(demos, views)  # every track scored, before the text encoder loads
    embeddings = embed_instructions(instructions, TextEncoderConfig(**meta["text_encoder"]))
    results = evaluate_track_model(
        model, dataset, demos, embeddings, views, stride=stride, seed=seed, progress=progress
    )
    return {
        "checkpoint": str(checkpoint),
        "split": split,
        "episodes": len(demos),
        "views": views,
        "results": results,
        "meta": {"preset": meta.get("preset"), "training": meta.get("training", {}), "dataset": meta["dataset"]},
    }


def track_report_markdown(evaluation: dict[str, Any], command: str, stride: int) -> str:
    """The held-out report `eval-tracks --markdown` writes, with the command and date."""
    from datetime import date

    meta, views = evaluation["meta"], evaluation["views"]
    training = meta.get("training", {})
    lines = [
        "# Track transformer: predicted vs true tracks on held-out episodes",
        "",
        f"Command: `{command}`  ",
        f"Date: {date.today().isoformat()}  ",
        f"Checkpoint: `{evaluation['checkpoint']}` (preset `{meta.get('preset')}`, {training.get('step', '?')} steps, "
        f"trained on {meta['dataset']['train_episodes']} episodes of `{meta['dataset']['path']}`)  ",
        f"Evaluated on: {evaluation['episodes']} '{evaluation['split']}' episodes, views {', '.join(views)}, a query "
        f"frame every {stride} steps, 32 points visible at the query frame per window.",
        "",
        "Errors in pixels at 128 px over visible future steps: ADE = mean over the 15 predicted steps, FDE = the "
        "16th. 'stay' is the trivial predictor that every point stays where it is.",
        "",
        "```",
        format_track_errors(evaluation["results"]),
        "```",
        "",
    ]
    return "\n".join(lines)
