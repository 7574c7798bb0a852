"""Predicted vs true tracks of a track transformer on a stored episode (`anytraj viz predict`)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch

from anytraj.data.format import Dataset
from anytraj.data.track_windows import visible_candidates, window
from anytraj.data.tracks_sidecar import TrackSidecar, sidecar_path
from anytraj.viz.tracks import point_colors, write_video

SCALE = 4


def draw_future(frame: np.ndarray, pred: np.ndarray, true: np.ndarray | None, vis: np.ndarray | None) -> np.ndarray:
    """One frame (H, W, 3) with each point's predicted future (K, H, 2) as a solid line ending in a
    filled dot, and its true future as a thin line ending in a hollow dot (where visible)."""
    H, W = frame.shape[:2]
    canvas = cv2.resize(frame, (W * SCALE, H * SCALE), interpolation=cv2.INTER_NEAREST)
    colors = point_colors(len(pred))
    to_px = np.array([W * SCALE, H * SCALE])
    for k in range(len(pred)):
        color = tuple(int(c) for c in colors[k])
        if true is not None:
            path = (true[k] * to_px).astype(np.int32)
            cv2.polylines(canvas, [path], False, color, 1, cv2.LINE_AA)
            if vis is None or vis[k, -1]:
                cv2.circle(canvas, tuple(int(v) for v in path[-1]), 4, color, 1, cv2.LINE_AA)
        path = (pred[k] * to_px).astype(np.int32)
        cv2.polylines(canvas, [path], False, color, 2, cv2.LINE_AA)
        cv2.circle(canvas, tuple(int(v) for v in path[-1]), 4, color, -1, cv2.LINE_AA)
    return canvas


@torch.no_grad()
def prediction_video(
    checkpoint: str | Path,
    dataset: str | Path,
    episode: str,
    view: str,
    out: str | Path,
    num_points: int = 32,
    fps: int = 10,
) -> Path:
    from anytraj.models.training_track_transformer import load_track_transformer
    from anytraj.text.encoder import TextEncoderConfig, embed_instructions

    model, meta = load_track_transformer(checkpoint)
    with Dataset(dataset) as ds, TrackSidecar(sidecar_path(dataset), ds) as sidecar:
        demo = ds.resolve_name(episode)
        frames = ds.episode(demo, keys=[f"{view}_rgb"]).obs[f"{view}_rgb"]
        instruction = str(ds.attrs(demo)["instruction"])
        tracks, vis = sidecar.tracks(demo, view)
    text = embed_instructions([instruction], TextEncoderConfig(**meta["text_encoder"]))[instruction]
    rng = np.random.default_rng(0)
    out_frames = []
    for t in range(len(frames)):
        tr, vi = window(tracks, vis, t, model.config.horizon)  # (H, N, 2), (H, N)
        candidates = visible_candidates(vi[0])
        idx = rng.choice(candidates, size=min(num_points, len(candidates)), replace=False)
        image = torch.from_numpy(frames[t]).permute(2, 0, 1)[None].float() / 255.0
        pred = model.predict(image, torch.from_numpy(text)[None], torch.from_numpy(tr[0, idx])[None])[0].float().numpy()
        out_frames.append(draw_future(frames[t], pred, tr[:, idx].transpose(1, 0, 2), vi[:, idx].T))
    return write_video(np.stack(out_frames), out, fps=fps)
