"""`anytraj annotate`: point tracks for every episode and view, into a sidecar file.

The source dataset is only ever opened read-only. Tracks go to `<name>.tracks.h5`, in the format
`anytraj.data.tracks_sidecar` documents (and reads back with `TrackSidecar`).

Each finished episode is written atomically to `<sidecar>.parts/`; a killed run resumes from
there, and the parts are merged into the sidecar (temp file + rename) at the end.
"""

from __future__ import annotations

import inspect
import json
import math
import shutil
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np
from tqdm.auto import tqdm

from anytraj.atomic import atomic_file, is_stale
from anytraj.data.format import Dataset
from anytraj.data.tracks_sidecar import FINGERPRINT_ATTR, sidecar_path
from anytraj.tracking.base import TrackContext
from anytraj.tracking.registry import make_tracker
from anytraj.tracking.sampling import SamplingConfig, sample_and_track
from anytraj.workers import check_backend, map_unordered


@dataclass
class AnnotateConfig:
    tracker: str = "sim"
    tracker_params: dict[str, Any] = field(default_factory=dict)
    views: list[str] | None = None  # None: every view of the dataset
    sampling: SamplingConfig = field(default_factory=SamplingConfig)
    seed: int = 0


def _episode_rng(seed: int, demo: str, view_index: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([seed, int(demo.removeprefix("demo_")), view_index]))


# -- worker side --------------------------------------------------------------------------
_TRACKERS: dict = {}


def _annotate_episode(dataset: str, demo: str, cfg_json: str, part: str) -> str:
    cfg = _config_from_json(cfg_json)
    key = (cfg.tracker, json.dumps(cfg.tracker_params, sort_keys=True))
    if key not in _TRACKERS:
        _TRACKERS[key] = make_tracker(cfg.tracker, **cfg.tracker_params)
    tracker = _TRACKERS[key]
    with Dataset(dataset, validate=False) as ds:
        episode = ds.episode(demo)
        views = cfg.views or ds.views()
    with atomic_file(part) as tmp, h5py.File(tmp, "w") as f:
        for view_index, view in enumerate(views):
            context = TrackContext(view=view, episode=episode, source=f"{dataset} {demo} {view}")
            video = episode.obs[f"{view}_rgb"]  # (T, H, W, 3)
            sampled = sample_and_track(tracker, video, context, cfg.sampling, _episode_rng(cfg.seed, demo, view_index))
            g = f.create_group(view)
            g.create_dataset("tracks", data=sampled.tracks.astype(np.float32), compression="gzip", compression_opts=4)
            g.create_dataset("vis", data=sampled.vis.astype(bool), compression="gzip", compression_opts=4)
            g.create_dataset("queries", data=sampled.queries)
            g.create_dataset("grid_queries", data=sampled.grid_queries)
            g.create_dataset("kept", data=sampled.kept)
            g.attrs["query_frame"] = sampled.query_frame
            g.attrs["fell_back"] = sampled.fell_back
    return demo


def _config_from_json(text: str) -> AnnotateConfig:
    raw = json.loads(text)
    raw["sampling"] = SamplingConfig(**raw["sampling"])
    return AnnotateConfig(**raw)


# -- driver side --------------------------------------------------------------------------
def annotate(
    dataset: str | Path,
    cfg: AnnotateConfig,
    out: str | Path | None = None,
    workers: int = 1,
    progress: bool = True,
    overwrite: bool = False,
    backend: str = "local",
    ray_address: str | None = None,
) -> Path:
    """Track every episode and view of `dataset`, on `workers` local processes or Ray tasks (`backend`,
    see `anytraj.workers.map_unordered`; the same tracks either way); returns the sidecar path.

    Every argument, the dataset and the tracker are checked before anything is written."""
    dataset = Path(dataset)
    out = Path(out) if out else sidecar_path(dataset)
    check_annotate_args(cfg, workers)
    check_backend(backend, workers, ray_address)
    if out.resolve() == dataset.resolve():
        raise ValueError(f"--out {out} is the source dataset itself; the sidecar must be another file")
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out} exists; pass --overwrite to annotate again")
    if out.is_dir():
        raise FileExistsError(f"--out {out} is a folder; give the sidecar's file name")
    with Dataset(dataset) as ds:  # validate once, up front
        demos = list(ds.demo_names)
        views = cfg.views or ds.views()
        unknown = [v for v in views if v not in ds.views()]
        if unknown:
            raise ValueError(f"{dataset}: no view(s) {unknown}; the dataset has {ds.views()}")
        if cfg.tracker == "sim":
            for demo in demos:
                if not ds.has_states(demo):
                    raise ValueError(
                        f"{dataset} {demo}: no stored simulator states, so the sim tracker cannot run; use --tracker lk"
                    )
        fingerprint = ds.fingerprint()
    check_tracker(cfg.tracker, cfg.tracker_params)  # fail early on a bad name or parameter
    cfg = AnnotateConfig(cfg.tracker, cfg.tracker_params, views, cfg.sampling, cfg.seed)
    cfg_json = json.dumps(asdict(cfg), sort_keys=True)

    parts = out.with_name(out.name + ".parts").resolve()  # absolute, as the dataset: for Ray workers
    made, tmps = not parts.exists(), set(parts.glob(".*.tmp-*"))  # what was there is never removed
    try:
        stamp = parts / "config.json"
        if stamp.exists() and stamp.read_text() != cfg_json:
            if any(parts.glob("demo_*.h5")):
                raise ValueError(
                    f"{parts} holds an interrupted annotation with other options; delete it or use the same ones"
                )
            stamp.unlink()  # a run that failed before finishing any episode: nothing to resume
        parts.mkdir(parents=True, exist_ok=True)
        stamp.write_text(cfg_json)

        todo = [d for d in demos if not _part_ok(parts / f"{d}.h5", views)]
        bar = tqdm(
            total=len(demos),
            initial=len(demos) - len(todo),
            desc=f"annotate ({cfg.tracker})",
            unit="ep",
            disable=not progress,
        )
        # In this process, on spawned workers or as Ray tasks; none outlives this one, however it ends.
        jobs = [(str(dataset.resolve()), d, cfg_json, str(parts / f"{d}.h5")) for d in todo]
        for _ in map_unordered(_annotate_episode, jobs, workers=workers, backend=backend, ray_address=ray_address):
            bar.update(1)
        bar.close()
        _merge(out, parts, demos, dataset, cfg, fingerprint)
    except BaseException as e:
        _remove_own(parts, made and not isinstance(e, KeyboardInterrupt), tmps)  # Ctrl-C: keep what resumes
        raise
    shutil.rmtree(parts)
    return out


def _remove_own(parts: Path, whole: bool, tmps: set[Path]) -> None:
    """After a failed run: the parts folder when this run made it (`whole`), else only the temporary
    files it left (those not in `tmps`, whose writer is gone); finished parts of an earlier run stay."""
    if whole:
        shutil.rmtree(parts, ignore_errors=True)
        return
    for tmp in set(parts.glob(".*.tmp-*")) - tmps:
        if is_stale(tmp):
            tmp.unlink(missing_ok=True)


def check_annotate_args(cfg: AnnotateConfig, workers: int = 1) -> None:
    """Refuse non-positive counts and sizes, negative or non-finite scales and seeds, bad view lists."""

    def integer(name: str, value: Any, low: int) -> None:
        if not isinstance(value, int) or isinstance(value, bool) or value < low:
            raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")

    def scale(name: str, value: Any) -> None:
        if not isinstance(value, int | float) or isinstance(value, bool) or not math.isfinite(value) or value < 0:
            raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")

    s = cfg.sampling
    integer("--grid-size (sampling.grid_size)", s.grid_size, 1)
    integer("--num-points (sampling.num_points)", s.num_points, 1)
    scale("--noise-std (sampling.noise_std)", s.noise_std)
    scale("--variance-threshold (sampling.variance_threshold)", s.variance_threshold)
    integer("sampling.seed", s.seed, 0)
    integer("--seed", cfg.seed, 0)
    integer("--workers", workers, 1)
    if not isinstance(cfg.tracker_params, dict):
        raise ValueError(f"tracker_params must be a dict, got {type(cfg.tracker_params).__name__}")
    if cfg.views is not None:
        if not cfg.views or not all(isinstance(v, str) and v.strip() for v in cfg.views):
            raise ValueError(f"--views: expected one or more view names, got {cfg.views!r}")
        twice = sorted({v for v in cfg.views if cfg.views.count(v) > 1})
        if twice:
            raise ValueError(f"--views names {twice} more than once")


def check_tracker(name: str, params: dict[str, Any]) -> None:
    """Build the tracker once: an unknown name, an unknown parameter or a value of the wrong type or
    range fails here with a message naming it (and the parameters the tracker takes)."""
    from anytraj.tracking.registry import TRACKERS, available_trackers

    if name not in TRACKERS:
        raise ValueError(f"unknown tracker {name!r}; expected one of {available_trackers()}")
    signature = inspect.signature(TRACKERS[name].__init__)
    known = {k: p for k, p in signature.parameters.items() if k != "self" and p.kind is p.POSITIONAL_OR_KEYWORD}
    unknown = sorted(set(params) - set(known))
    if unknown:
        raise ValueError(f"tracker {name!r} has no parameter(s) {unknown}; it takes {sorted(known)}")
    for key, value in params.items():
        default = known[key].default
        kinds = (int, float) if isinstance(default, float) else (type(default),)
        if default is not inspect.Parameter.empty and default is not None and not isinstance(value, kinds):
            raise ValueError(f"tracker {name!r} parameter {key}: expected {type(default).__name__}, got {value!r}")
        if isinstance(value, bool) and not isinstance(default, bool) and default is not None:
            raise ValueError(f"tracker {name!r} parameter {key}: expected {type(default).__name__}, got {value!r}")
    try:
        make_tracker(name, **params)
    except (TypeError, ValueError) as e:
        raise ValueError(f"tracker {name!r}: {e}") from e


def _part_ok(path: Path, views: list[str]) -> bool:
    try:
        with h5py.File(path, "r") as f:
            return all(f"{v}/tracks" in f and f"{v}/vis" in f for v in views)
    except (OSError, KeyError):
        return False


def _merge(out: Path, parts: Path, demos: list[str], dataset: Path, cfg: AnnotateConfig, fingerprint: str) -> None:
    import anytraj

    with atomic_file(out) as tmp, h5py.File(tmp, "w") as dst:
        data = dst.create_group("data")
        for demo in demos:
            with h5py.File(parts / f"{demo}.h5", "r") as src:
                group = data.create_group(demo)
                for view in src:
                    src.copy(src[view], group, name=view)
        dst.attrs.update(
            {
                "tracker": cfg.tracker,
                "tracker_params": json.dumps(make_tracker(cfg.tracker, **cfg.tracker_params).params()),
                "sampling": json.dumps(asdict(cfg.sampling)),
                "seed": cfg.seed,
                "views": json.dumps(cfg.views),
                "source": dataset.name,
                FINGERPRINT_ATTR: fingerprint,  # what TrackSidecar(path, dataset) checks the dataset against
                "anytraj_version": anytraj.__version__,
            }
        )
