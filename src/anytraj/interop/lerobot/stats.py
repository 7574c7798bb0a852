"""LeRobot's feature stats: min, max, mean and std over frames, and the count of frames; images per
channel, in [0, 1], shape (3, 1, 1). Per episode (its stats/<key>/<stat> columns of meta/episodes)
and over the dataset (meta/stats.json, accumulated episode by episode), for every feature.

A dimension that never changes keeps its true std of 0 (and min == max): LeRobot's normaliser
divides by `std + eps` (MEAN_STD) and puts eps in place of a zero `max - min` (MIN_MAX), so such a
dimension normalises to 0 (or -1), not NaN, in float32 and bfloat16 (not in float16, where its eps
of 1e-8 is 0). The export lists them in info.json under anytraj.constant_dims (`constant_dims`),
for a policy config that would rather leave them out of its inputs."""

from __future__ import annotations

from typing import Any

import numpy as np

STATS = ("min", "max", "mean", "std", "count")


def episode_stats(values: np.ndarray, image: bool = False) -> dict[str, Any]:
    """The stats of (n, ...) values: (n, D) numbers or (n, H, W, 3) uint8 images."""
    if image:
        moments = Moments(image=True)
        moments.add(values)
        return moments.result()
    v = values.astype(np.float64)
    return _as_stats(values.min(axis=0), values.max(axis=0), v.mean(axis=0), v.std(axis=0), len(values), image)


def stats_columns(stats: dict[str, dict[str, Any] | None], keys: list[str]) -> dict[str, Any]:
    """An episode's stats as its meta/episodes columns stats/<key>/<stat> (None: no frames)."""
    return {
        f"stats/{key}/{stat}": None if stats.get(key) is None else stats[key][stat] for key in keys for stat in STATS
    }


class Moments:
    """Dataset-wide stats, accumulated episode by episode (the same numbers as over all frames at once)."""

    def __init__(self, image: bool = False) -> None:
        self.image = image
        self.frames = 0  # LeRobot's count: frames
        self.n = 0  # values averaged per component (images: every pixel of every frame)
        self.sum = self.sumsq = self.min = self.max = None

    def add(self, values: np.ndarray) -> None:
        step = 32 if self.image else max(len(values), 1)  # frames at a time: a float64 copy of 32 frames at most
        for start in range(0, len(values), step):
            self._add(values[start : start + step])

    def _add(self, values: np.ndarray) -> None:
        axes = (0, 1, 2) if self.image else 0
        v = values.astype(np.float64)
        s, sq = v.sum(axis=axes), (v * v).sum(axis=axes)
        lo, hi = values.min(axis=axes), values.max(axis=axes)
        if self.sum is None:
            self.sum, self.sumsq, self.min, self.max = s, sq, lo, hi
        else:
            self.sum, self.sumsq = self.sum + s, self.sumsq + sq
            self.min, self.max = np.minimum(self.min, lo), np.maximum(self.max, hi)
        self.frames += len(values)
        self.n += int(np.prod(values.shape[:3])) if self.image else len(values)

    def result(self) -> dict[str, Any] | None:
        if self.sum is None:
            return None
        mean = self.sum / self.n
        std = np.sqrt(np.maximum(self.sumsq / self.n - mean * mean, 0.0))
        return _as_stats(self.min, self.max, mean, std, self.frames, self.image)


def dataset_stats(moments: dict[str, Moments]) -> dict[str, dict[str, Any]]:
    """meta/stats.json: every feature that has frames."""
    results = {key: m.result() for key, m in moments.items()}
    return {key: r for key, r in results.items() if r is not None}


def _as_stats(lo: np.ndarray, hi: np.ndarray, mean: np.ndarray, std: np.ndarray, frames: int, image: bool) -> dict:
    form = _channels if image else np.asarray
    return {
        "min": form(lo).tolist(),
        "max": form(hi).tolist(),
        "mean": form(mean).tolist(),
        "std": form(std).tolist(),
        "count": [frames],
    }


def _channels(values: np.ndarray) -> np.ndarray:
    """Per-channel image stats as LeRobot stores them: in [0, 1], shape (3, 1, 1)."""
    return (np.asarray(values, dtype=np.float64) / 255.0).reshape(3, 1, 1)


def constant_dims(stats: dict[str, dict[str, Any]], features: dict[str, dict[str, Any]]) -> dict[str, list[int]]:
    """Per numeric feature (not videos), the dimensions whose std over the dataset is 0."""
    out = {}
    for key, entry in stats.items():
        if features.get(key, {}).get("dtype") in ("video", "image"):
            continue
        dims = [i for i, (lo, hi) in enumerate(zip(entry["min"], entry["max"], strict=True)) if lo == hi]
        if dims:
            out[key] = dims
    return out
