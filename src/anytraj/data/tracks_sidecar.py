"""The track sidecar format: point tracks of a dataset, in a file next to it.

Tracks never go into the source dataset (it is only ever opened read-only, and several trackers
can be compared on the same data). `anytraj annotate` (`anytraj.tracking.annotate`) writes them to
`<name>.tracks.h5`:

    /                         attrs: tracker, tracker_params (JSON), sampling (JSON), seed, source, views (JSON),
                                     anytraj_version
    data/demo_<i>/<view>/tracks        (T, N, 2) float32 normalized (x, y)
    data/demo_<i>/<view>/vis           (T, N) bool
    data/demo_<i>/<view>/queries       (N, 3) float64 (t, x, y) the sampled queries
    data/demo_<i>/<view>/grid_queries  (n*n, 3) the initial grid; `kept` (n*n,) bool its moving points
    data/demo_<i>/<view>               attrs: query_frame, fell_back

Demo names are the dataset's; every episode holds every view listed in the `views` attribute.
"""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np

from anytraj.data.format import Dataset

SIDECAR_SUFFIX = ".tracks.h5"


def sidecar_path(dataset: str | Path) -> Path:
    """`data/mw10.h5` -> `data/mw10.tracks.h5`."""
    dataset = Path(dataset)
    return dataset.with_name(dataset.stem + SIDECAR_SUFFIX)


class TrackSidecar:
    """Read-only view of a `.tracks.h5` file, checked against its dataset."""

    def __init__(self, path: str | Path, dataset: Dataset | None = None) -> None:
        self.path = Path(path)
        if not self.path.exists():
            raise FileNotFoundError(f"{self.path}: no track sidecar; run `anytraj annotate` on its dataset first")
        self.file = h5py.File(self.path, "r")
        if "data" not in self.file or "tracker" not in self.file.attrs:
            raise ValueError(f"{self.path}: not a track sidecar (expected a 'data' group and a 'tracker' attribute)")
        self.tracker = str(self.file.attrs["tracker"])
        self.views: list[str] = json.loads(self.file.attrs["views"])
        self.attrs = dict(self.file.attrs)
        if dataset is not None:
            missing = [d for d in dataset.demo_names if d not in self.file["data"]]
            if missing:
                raise ValueError(f"{self.path}: no tracks for {missing[:5]} of {dataset.path}; annotate it again")
            for demo in dataset.demo_names:
                for view in self.views:
                    T = self.file[f"data/{demo}/{view}/tracks"].shape[0]
                    if dataset.length(demo) != T:
                        raise ValueError(
                            f"{self.path} {demo}/{view}: tracks have {T} frames, the episode has {dataset.length(demo)}"
                        )

    def tracks(self, demo: str, view: str) -> tuple[np.ndarray, np.ndarray]:
        """(T, N, 2) float32 normalized tracks and (T, N) bool visibility."""
        key = f"data/{demo}/{view}"
        if key not in self.file:
            raise KeyError(f"{self.path}: no tracks for {demo} view {view!r} (views: {self.views})")
        g = self.file[key]
        return g["tracks"][()], g["vis"][()]

    def group(self, demo: str, view: str) -> h5py.Group:
        return self.file[f"data/{demo}/{view}"]

    def close(self) -> None:
        self.file.close()

    def __enter__(self) -> TrackSidecar:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
