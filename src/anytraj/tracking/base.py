"""The tracker interface, and `register_tracker` for the modules that implement it.

A tracker maps a video and query points to point tracks:

    track(video (T, H, W, 3) uint8, queries (N, 3) float (t, x, y))
        -> tracks (T, N, 2) float32, visibility (T, N) bool

`t` is a frame index, (x, y) are normalized image coordinates in [0, 1] (x right, y down,
pixel centres at (i + 0.5) / W), and tracks use the same normalized coordinates. Trackers
that need more than pixels (the simulator tracker needs the stored simulator state) receive
it through `TrackContext`.

A tracker module imports only this one and registers its class with `@register_tracker(name)`;
look trackers up through `anytraj.tracking.registry` (`make_tracker`, `TRACKERS`), which imports
the built-in tracker modules.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass
class TrackContext:
    """What a dataset knows about a video beyond its pixels."""

    view: str = ""  # e.g. "agentview"
    states: np.ndarray | None = None  # (T, S) float64 simulator state per frame
    sim: dict[str, np.ndarray] = field(default_factory=dict)  # the episode's sim/ group
    sim_attrs: dict[str, Any] = field(default_factory=dict)
    source: str = ""  # "file.h5 demo_3", for error messages
    episode: Any = None  # the whole `data.format.Episode`, for trackers that rebuild its scene


class Tracker(ABC):
    name: str = ""

    @abstractmethod
    def track(
        self, video: np.ndarray, queries: np.ndarray, context: TrackContext | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """(T, H, W, 3) uint8 video, (N, 3) queries -> (T, N, 2) float32 tracks, (T, N) bool visibility."""

    def params(self) -> dict[str, Any]:
        """The parameters that determine this tracker's output (stored next to the tracks)."""
        return {}

    @classmethod
    def recorded_params(cls, params: dict[str, Any]) -> dict[str, Any]:
        """Parameters a sidecar recorded for this tracker, in today's terms (e.g. a parameter added since,
        with the value that made those tracks); as they are by default."""
        return dict(params)


# name -> tracker class, filled by `register_tracker`; read it through `anytraj.tracking.registry`.
_REGISTERED: dict[str, type[Tracker]] = {}


def register_tracker(name: str) -> Callable[[type[Tracker]], type[Tracker]]:
    def decorate(cls: type[Tracker]) -> type[Tracker]:
        cls.name = name
        _REGISTERED[name] = cls
        return cls

    return decorate


def check_track_inputs(video: np.ndarray, queries: np.ndarray, where: str = "") -> tuple[np.ndarray, np.ndarray]:
    """Validate the shared input contract; returns (video, queries as float64)."""
    prefix = f"{where}: " if where else ""
    video = np.asarray(video)
    if video.ndim != 4 or video.shape[-1] != 3 or video.dtype != np.uint8:
        raise ValueError(f"{prefix}video must be (T, H, W, 3) uint8, got {video.shape} {video.dtype}")
    if video.shape[0] == 0:
        raise ValueError(f"{prefix}video has no frames")
    queries = np.asarray(queries, dtype=np.float64)
    if queries.ndim != 2 or queries.shape[1] != 3:
        raise ValueError(f"{prefix}queries must be (N, 3) as (t, x, y), got {queries.shape}")
    t, xy = queries[:, 0], queries[:, 1:]
    bad_t = (t < 0) | (t > video.shape[0] - 1) | (t != np.round(t))
    if bad_t.any():
        i = int(np.flatnonzero(bad_t)[0])
        raise ValueError(f"{prefix}query {i} has frame index {t[i]}; expected an integer in [0, {video.shape[0] - 1}]")
    bad_xy = ~np.all((xy >= 0.0) & (xy <= 1.0), axis=1)
    if bad_xy.any():
        i = int(np.flatnonzero(bad_xy)[0])
        raise ValueError(
            f"{prefix}query {i} at (x, y) = {tuple(xy[i])} lies outside the image; expected normalized coordinates in [0, 1]"
        )
    return video, queries
