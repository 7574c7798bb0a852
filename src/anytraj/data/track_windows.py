"""Training windows for the track transformer: (image at t, instruction, K points' next H steps).

One sample = one episode, one view, one query frame t of an annotated dataset (action-free
episodes included). Its K points are drawn from the points visible at t; their positions
t..t+H-1 are the target, padded by repeating the last frame at the episode end. With
`augment`, ColorJitter changes the image and RandomShift moves image and tracks together.
All randomness comes from (seed, epoch, index), so any order, worker count or resume point
sees the same samples.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from anytraj.data.augment import jitter_affine, planar_float, random_shift
from anytraj.data.format import Dataset
from anytraj.data.tracks_sidecar import TrackSidecar, sidecar_path
from anytraj.data.windows import H5WindowDataset


@dataclass
class WindowConfig:
    num_points: int = 32  # K points per sample
    horizon: int = 16  # H steps t..t+H-1
    augment: bool = False
    shift_pad: int = 4  # RandomShift: up to this many pixels each way (DrQ uses 4 at 84 px)
    color_jitter: bool = True
    seed: int = 0


# Occluded points may sit far outside the image (a point behind the wrist camera projects
# anywhere): targets are clamped to one image beyond each border so they cannot dominate the loss.
TRACK_RANGE = (-1.0, 2.0)


def window(tracks: np.ndarray, vis: np.ndarray, t: int, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """(T, N, 2), (T, N) -> positions and visibility at t..t+H-1 (H, N, 2), (H, N), last frame repeated."""
    steps = np.minimum(np.arange(t, t + horizon), len(tracks) - 1)
    return np.clip(tracks[steps], *TRACK_RANGE), vis[steps]


def visible_candidates(vis_at_query: np.ndarray) -> np.ndarray:
    """Indices of the points visible at the query frame (N,) bool; all points if none is."""
    return np.flatnonzero(vis_at_query) if vis_at_query.any() else np.arange(len(vis_at_query))


def choose_points(vis_at_query: np.ndarray, num: int, rng: np.random.Generator) -> np.ndarray:
    """`num` point indices among the visible ones, with replacement only when there are too few."""
    candidates = visible_candidates(vis_at_query)
    return rng.choice(candidates, size=num, replace=len(candidates) < num)


class TrackWindowDataset(H5WindowDataset):
    """Map-style dataset of track-transformer samples (see module docstring).

    Items: "image" (3, H, W) float32 in [0, 1], "text_emb" (D,), "tracks" (K, horizon, 2)
    normalized, "vis" (K, horizon) bool, plus "index".
    """

    def __init__(
        self,
        dataset: str | Path,
        demos: list[str],
        text_embeddings: dict[str, np.ndarray],
        cfg: WindowConfig,
        views: list[str] | None = None,
        tracks: str | Path | None = None,
    ) -> None:
        super().__init__(dataset, cfg.seed)
        self.cfg = cfg
        with Dataset(self.path) as ds, TrackSidecar(tracks or sidecar_path(self.path), ds) as sidecar:
            self.views = views or sidecar.views
            missing = [v for v in self.views if v not in sidecar.views]
            if missing:
                raise ValueError(f"{sidecar.path}: no tracks for view(s) {missing}; it has {sidecar.views}")
            self.instructions = {d: str(ds.attrs(d)["instruction"]) for d in demos}
            self.tasks = {d: str(ds.attrs(d)["task"]) for d in demos}
            unknown = sorted({i for i in self.instructions.values() if i not in text_embeddings})
            if unknown:
                raise ValueError(f"no text embedding for instruction(s) {unknown[:3]}")
            self.text = {d: np.asarray(text_embeddings[i], dtype=np.float32) for d, i in self.instructions.items()}
            # Tracks are small (hundreds of MB for mw10): keep them in memory; images stay on disk.
            self.tracks: dict[tuple[str, str], tuple[np.ndarray, np.ndarray]] = {
                (d, v): sidecar.tracks(d, v) for d in demos for v in self.views
            }
            side = ds.image_size(self.views, demos)  # square frames of one size, or refused naming the episode
            self.image_size = (side, side)
        # (demo, view, t) for every frame: the flat sample index.
        self.samples = [(d, v, t) for d in demos for v in self.views for t in range(len(self.tracks[(d, v)][0]))]

    def __len__(self) -> int:
        return len(self.samples)

    def _image(self, demo: str, view: str, t: int) -> np.ndarray:
        return self.file[f"data/{demo}/obs/{view}_rgb"][t]  # (H, W, 3) uint8

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        demo, view, t = self.samples[index]
        rng = self.sample_rng(index)
        image = self._image(demo, view, t)  # (H, W, 3) uint8
        all_tracks, all_vis = self.tracks[(demo, view)]
        tracks, vis = window(all_tracks, all_vis, t, self.cfg.horizon)  # (H, N, 2), (H, N)
        chosen = choose_points(vis[0], self.cfg.num_points, rng)  # K points visible at the query frame
        tracks, vis = tracks[:, chosen].transpose(1, 0, 2), vis[:, chosen].T  # (K, H, 2), (K, H)
        affine = None
        if self.cfg.augment:
            image, dx, dy = random_shift(image, self.cfg.shift_pad, rng)
            H, W = image.shape[:2]
            tracks = tracks + np.array([dx / W, dy / H], dtype=np.float32)
            if self.cfg.color_jitter:
                affine = jitter_affine(image, rng, input_scale=1 / 255)
        return {
            "image": torch.from_numpy(planar_float(image, affine)),  # (3, H, W)
            "text_emb": torch.from_numpy(self.text[demo]),
            "tracks": torch.from_numpy(np.ascontiguousarray(tracks, dtype=np.float32)),
            "vis": torch.from_numpy(np.ascontiguousarray(vis)),
            "index": torch.tensor(index),
        }
