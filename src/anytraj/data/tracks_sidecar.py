"""The track sidecar format: point tracks of a dataset, in a file next to it.

Tracks never go into the source dataset (it is only ever opened read-only, and several trackers
can be compared on the same data). `anytraj annotate` (`anytraj.tracking.annotate`) writes them to
`<name>.tracks.h5`:

    /                         attrs: tracker, tracker_params (JSON), sampling (JSON), seed, source, views (JSON),
                                     source_fingerprint (`Dataset.fingerprint()` of the source), anytraj_version
    data/demo_<i>/<view>/tracks        (T, N, 2) float32 normalized (x, y)
    data/demo_<i>/<view>/vis           (T, N) bool
    data/demo_<i>/<view>/queries       (N, 3) float64 (t, x, y) the sampled queries
    data/demo_<i>/<view>/grid_queries  (n*n, 3) the initial grid; `kept` (n*n,) bool its moving points
    data/demo_<i>/<view>               attrs: query_frame, fell_back

Demo names are the dataset's; every episode holds every view listed in the `views` attribute.

`TrackSidecar(path, dataset)` validates it like `Dataset` validates a dataset: on open, from
metadata only, the structure (attrs, every demo and view of the dataset and no other, shapes,
dtypes, lengths T per episode, stored chunks) and, when the sidecar records one, the source
fingerprint (sidecars written before it existed are checked without it); the values (finite
tracks, at least one visible point) when they are read, or all at once with `check_values()`.
Every problem raises `SidecarFormatError` (a ValueError) naming the file, episode, view and key.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, NoReturn

import h5py
import numpy as np

from anytraj.data.format import Dataset, DatasetFormatError, check_links, check_stored, hdf5_reason, read_attrs

SIDECAR_SUFFIX = ".tracks.h5"
FINGERPRINT_ATTR = "source_fingerprint"


class SidecarFormatError(ValueError):
    """A track sidecar that cannot be read, does not follow the format, or belongs to another dataset."""


class SidecarKeyError(KeyError, ValueError):
    """An episode or view that the sidecar does not hold (a KeyError, reported like bad input)."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""


def sidecar_path(dataset: str | Path) -> Path:
    """`data/mw10.h5` -> `data/mw10.tracks.h5`."""
    dataset = Path(dataset)
    return dataset.with_name(dataset.stem + SIDECAR_SUFFIX)


class TrackSidecar:
    """Read-only view of a `.tracks.h5` file, checked against its dataset (see the module docstring)."""

    def __init__(self, path: str | Path, dataset: Dataset | None = None) -> None:
        self.path = Path(path)
        if not self.path.exists():
            raise FileNotFoundError(f"{self.path}: no track sidecar; run `anytraj annotate` on its dataset first")
        if self.path.is_dir():
            raise SidecarFormatError(f"{self.path}: is a folder, not a track sidecar file")
        try:
            self.file = h5py.File(self.path, "r")
        except OSError as e:
            msg = f"not a readable track sidecar ({hdf5_reason(e)}); annotate the dataset again"
            raise SidecarFormatError(f"{self.path}: {msg}") from e
        self._checked: set[tuple[str, str]] = set()  # (demo, view) whose values were checked
        try:
            self._open(dataset)
        except BaseException:
            self.file.close()
            raise

    # -- validation ---------------------------------------------------------------------------

    def _fail(self, where: str, msg: str) -> NoReturn:
        raise SidecarFormatError(f"{self.path}{' ' + where if where else ''}: {msg}")

    def _open(self, dataset: Dataset | None) -> None:
        try:  # before anything is followed; then every attribute must be UTF-8 text where it is text
            check_links(self.path, self.file)
            self.attrs = read_attrs(str(self.path), self.file)
        except DatasetFormatError as e:
            raise SidecarFormatError(str(e)) from None
        if not isinstance(self.file.get("data"), h5py.Group) or "tracker" not in self.file.attrs:
            self._fail("", "not a track sidecar (expected a 'data' group and a 'tracker' attribute)")
        self.tracker = str(_text(self.attrs["tracker"]))
        if "views" not in self.attrs:
            self._fail("", "missing attribute 'views'")
        try:
            views = json.loads(_text(self.attrs["views"]))
        except (json.JSONDecodeError, TypeError, UnicodeDecodeError) as e:
            self._fail("", f"attribute 'views' is not JSON ({e})")
        if not isinstance(views, list) or not views or not all(isinstance(v, str) and v for v in views):
            self._fail("", f"attribute 'views': expected a non-empty JSON list of view names, found {views!r}")
        if len(set(views)) != len(views):
            self._fail("", f"attribute 'views' names a view twice: {views}")
        self.views: list[str] = views
        self.fingerprint: str | None = None
        if FINGERPRINT_ATTR in self.attrs:
            self.fingerprint = str(_text(self.attrs[FINGERPRINT_ATTR]))

        data: h5py.Group = self.file["data"]
        self.demo_names: list[str] = list(data.keys())
        if dataset is not None:
            self._match(dataset)
        lengths = {d: dataset.length(d) for d in dataset.demo_names} if dataset is not None else {}
        for demo in self.demo_names:
            if not isinstance(data[demo], h5py.Group):
                self._fail(demo, "expected a group of views, found a dataset")
            for view in self.views:
                self._check_group(demo, view, lengths.get(demo))

    def _match(self, dataset: Dataset) -> None:
        """The sidecar must be the one made for `dataset`: its fingerprint, demos and views."""
        source = self.attrs.get("source")
        if self.fingerprint is None and source is not None and str(_text(source)) != dataset.path.name:
            # Without a fingerprint, the file name the sidecar was made from is all that tells datasets apart.
            self._fail(
                "",
                f"attribute 'source' names {_text(source)!r}, not {dataset.path.name!r}, and the sidecar records no "
                f"'{FINGERPRINT_ATTR}' to show it was made for {dataset.path}; annotate {dataset.path} again",
            )
        if self.fingerprint is not None and self.fingerprint != dataset.fingerprint():
            self._fail(
                "",
                f"attribute '{FINGERPRINT_ATTR}' does not match {dataset.path}: these tracks were made for another "
                f"dataset (source {_text(self.attrs.get('source', '?'))!r}); annotate {dataset.path} again",
            )
        names = set(self.demo_names)
        missing = [d for d in dataset.demo_names if d not in names]
        if missing:
            self._fail("", f"no tracks for {missing[:5]} of {dataset.path}; annotate it again")
        known = set(dataset.demo_names)
        extra = [d for d in self.demo_names if d not in known]
        if extra:
            self._fail(
                "", f"tracks for episodes {extra[:5]} that {dataset.path} does not hold: made for another dataset"
            )
        unknown = [v for v in self.views if v not in dataset.views()]
        if unknown:
            self._fail("", f"attribute 'views' names {unknown}, which {dataset.path} does not have ({dataset.views()})")

    def _check_group(self, demo: str, view: str, T: int | None) -> None:
        """Shapes, dtypes and stored chunks of one episode's view, from metadata only."""
        where = f"{demo} view {view}"
        group = self.file.get(f"data/{demo}/{view}")
        if not isinstance(group, h5py.Group):
            self._fail(where, f"missing group data/{demo}/{view} (the 'views' attribute lists {self.views})")
        arrays = {}
        for key in ("tracks", "vis"):
            ds = group.get(key)
            if not isinstance(ds, h5py.Dataset):
                self._fail(where, f"{key}: missing dataset")
            arrays[key] = ds
        tracks, vis = arrays["tracks"], arrays["vis"]
        if tracks.dtype != np.float32:
            self._fail(where, f"tracks: expected dtype float32, found {tracks.dtype}")
        if tracks.ndim != 3 or tracks.shape[2] != 2:
            self._fail(where, f"tracks: expected shape (T, N, 2), found {tracks.shape}")
        if tracks.shape[1] == 0:
            self._fail(where, f"tracks: no points (shape {tracks.shape})")
        if T is not None and tracks.shape[0] != T:
            self._fail(where, f"tracks: {tracks.shape[0]} frames, but the episode has {T}")
        if vis.dtype != np.bool_:
            self._fail(where, f"vis: expected dtype bool, found {vis.dtype}")
        if vis.shape != tracks.shape[:2]:
            self._fail(where, f"vis: expected shape (T, N) = {tracks.shape[:2]} as tracks, found {vis.shape}")
        T, N = tracks.shape[:2]
        optional = {"queries": (N, 3), "grid_queries": None, "kept": None}  # checked where present
        for key, shape in optional.items():
            ds = group.get(key)
            if ds is not None and not isinstance(ds, h5py.Dataset):
                self._fail(where, f"{key}: expected a dataset, found a group")
            if ds is not None and shape is not None and ds.shape != shape:
                self._fail(where, f"{key}: expected shape {shape}, found {ds.shape}")
        grid, kept = group.get("grid_queries"), group.get("kept")
        if grid is not None and (grid.ndim != 2 or grid.shape[1] != 3):
            self._fail(where, f"grid_queries: expected shape (M, 3), found {grid.shape}")
        M = len(grid) if grid is not None else None
        if kept is not None and (kept.dtype != np.bool_ or kept.ndim != 1 or (M is not None and len(kept) != M)):
            self._fail(
                where, f"kept: expected shape ({M or 'M'},) bool as grid_queries, found {kept.shape} {kept.dtype}"
            )
        if "query_frame" in group.attrs:
            frame = group.attrs["query_frame"]
            if not isinstance(frame, int | np.integer) or isinstance(frame, bool | np.bool_) or not 0 <= frame < T:
                self._fail(where, f"attribute 'query_frame': expected a frame in [0, {T}), found {_text(frame)!r}")
        for key in ("tracks", "vis", *(k for k in optional if k in group)):
            try:
                check_stored(self._where_text(where), key, group[key])
            except ValueError as e:
                raise SidecarFormatError(str(e)) from None

    def _where_text(self, where: str) -> str:
        return f"{self.path} {where}"

    def _check_values(self, demo: str, view: str, tracks: np.ndarray, vis: np.ndarray) -> None:
        where = f"{demo} view {view}"
        bad = ~np.isfinite(tracks)
        if bad.any():
            t, n, _ = np.argwhere(bad)[0]
            self._fail(where, f"tracks: expected finite values, found NaN/inf (first at frame {t}, point {n})")
        if not vis.any():
            self._fail(where, "vis: no point is visible in any frame (nothing to train on or score)")
        self._checked.add((demo, view))

    def check_values(self, demos: list[str] | None = None, views: list[str] | None = None) -> None:
        """Read and check the tracks of `demos` x `views` (default: all) now, before any work starts."""
        for demo in self.demo_names if demos is None else demos:
            for view in self.views if views is None else views:
                if (demo, view) not in self._checked:
                    self.tracks(demo, view)

    # -- access -------------------------------------------------------------------------------

    def _group(self, demo: str, view: str) -> h5py.Group:
        key = f"data/{demo}/{view}"
        if view not in self.views or key not in self.file:
            raise SidecarKeyError(f"{self.path}: no tracks for {demo} view {view!r} (views: {self.views})")
        return self.file[key]

    def tracks(self, demo: str, view: str) -> tuple[np.ndarray, np.ndarray]:
        """(T, N, 2) float32 normalized tracks and (T, N) bool visibility, checked (finite, some visible)."""
        g = self._group(demo, view)
        tracks, vis = g["tracks"][()], g["vis"][()]
        self._check_values(demo, view, tracks, vis)
        return tracks, vis

    def sampling(self, demo: str, view: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
        """How the points were chosen: the grid (M, 3), which grid points kept moving (M,) bool, the
        resampled queries (N, 3) as (t, x, y), and the grid's query frame."""
        g = self._group(demo, view)
        where = f"{demo} view {view}"
        for key in ("grid_queries", "kept", "queries"):
            if key not in g:
                self._fail(where, f"{key}: missing dataset")
        if "query_frame" not in g.attrs:
            self._fail(where, "missing attribute 'query_frame'")
        grid, kept, queries = g["grid_queries"][()], g["kept"][()], g["queries"][()]
        for key, values in (("grid_queries", grid), ("queries", queries)):
            if values.dtype.kind != "f" or not np.isfinite(values).all():
                self._fail(where, f"{key}: expected finite float values")
        return grid, kept, queries, int(g.attrs["query_frame"])

    def group(self, demo: str, view: str) -> h5py.Group:
        return self._group(demo, view)

    def close(self) -> None:
        self.file.close()

    def __enter__(self) -> TrackSidecar:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _text(value: Any) -> Any:
    """An HDF5 attr as plain Python text where it is bytes."""
    if isinstance(value, bytes):
        return value.decode()
    if isinstance(value, np.generic):
        return value.item()
    return value
