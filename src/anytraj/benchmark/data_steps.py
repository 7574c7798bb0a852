"""The benchmark's data steps: the dataset (collected by the run, or given and fingerprinted by what it records)
and its tracks (annotated, or the given sidecar), and the held-out split. Nothing runs when they are planned."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

from anytraj.benchmark.config import BenchmarkConfig, benchmark_tracker_params
from anytraj.benchmark.graph import Step, noop
from anytraj.config_io import dataclass_from_dict


def data_steps(
    cfg: BenchmarkConfig, out: Path, tasks: list[str], progress: bool, with_tracks: bool = True
) -> tuple[Path, Step, str]:
    """(dataset path, the step that makes its tracks (or, without `with_tracks`, the dataset), the held-out
    split) - nothing runs here."""
    from anytraj.data.tracks_sidecar import sidecar_path
    from anytraj.envs.collect import CollectConfig, collect, splits_for
    from anytraj.tracking.annotate import AnnotateConfig, annotate

    run_params, recorded_params = benchmark_tracker_params(cfg)
    annotate_cfg = AnnotateConfig(tracker=cfg.tracker, tracker_params=run_params)
    annotate_config = json.loads(json.dumps(dataclasses.asdict(AnnotateConfig(cfg.tracker, recorded_params))))
    if cfg.dataset:
        dataset = Path(cfg.dataset).resolve()
        if not dataset.is_file():
            raise FileNotFoundError(f"--dataset {dataset} does not exist")
        recorded = _recorded_collect_config(dataset)
        composed = _recorded_composition(dataset) if recorded is None else None
        if recorded is not None:  # collected by anytraj: the same fingerprint as the benchmark's own collection
            data = Step("collect", recorded, [], [], noop)
        elif composed is not None:  # merged from collected datasets: fingerprinted by their configs
            data = Step("compose", composed, [], [], noop)
        else:
            stat = dataset.stat()
            data = Step(
                "dataset", {"dataset": str(dataset), "bytes": stat.st_size, "mtime": stat.st_mtime}, [], [], noop
            )
        from anytraj.data.splits import held_out_split

        split = held_out_split(dataset)
    else:
        dataset = out / "data" / f"{'tasks' if cfg.tasks else cfg.suite}.h5"
        collect_cfg = CollectConfig(
            tasks=tasks,
            episodes_per_task=cfg.episodes_per_task,
            labeled_per_task=cfg.labeled_per_task,
            image_size=cfg.image_size,
            seed=cfg.collect_seed,
            env_name=cfg.env,
        )

        def run_collect(resume: bool) -> None:
            # a dataset already there was merged just before an interruption, unless another config made it
            if dataset.exists() and _recorded_collect_config(dataset) != dataclasses.asdict(collect_cfg):
                dataset.unlink()  # the run folder's own output of an earlier config: made again
            if not dataset.exists():
                collect(dataset, collect_cfg, workers=cfg.workers, progress=progress)

        parts = dataset.with_name(dataset.name + ".parts")
        data = Step("collect", dataclasses.asdict(collect_cfg), [], [dataset, parts], run_collect)
        split = "valid" if splits_for(collect_cfg)["valid"] else "all"

    if not with_tracks:
        return dataset, data, split
    sidecar = sidecar_path(dataset)
    if cfg.dataset and sidecar.exists():
        _check_sidecar(sidecar, dataset)  # tracks of another version of the dataset: say so before anything runs
        recorded = _recorded_annotate_config(sidecar, dataset, cfg)
        if recorded == annotate_config:  # the tracks the benchmark would make: the same fingerprint
            return dataset, Step("annotate", annotate_config, [data], [], noop), split
        stat = sidecar.stat()  # other tracks brought along: taken as they are
        given = {"tracks": str(sidecar), "bytes": stat.st_size, "mtime": stat.st_mtime}
        return dataset, Step("tracks", given, [data], [], noop), split

    def run_annotate(resume: bool) -> None:
        if not sidecar.exists():
            annotate(dataset, annotate_cfg, workers=cfg.workers, progress=progress)

    parts = sidecar.with_name(sidecar.name + ".parts")
    return dataset, Step("annotate", annotate_config, [data], [sidecar, parts], run_annotate), split


def _check_sidecar(sidecar: Path, dataset: Path) -> None:
    """Raise SidecarFormatError, naming the file, when `sidecar` does not hold tracks of `dataset` as it is."""
    from anytraj.data.format import Dataset
    from anytraj.data.tracks_sidecar import TrackSidecar

    with Dataset(dataset) as ds, TrackSidecar(sidecar, ds):
        pass


def _recorded_collect_config(dataset: Path) -> dict[str, Any] | None:
    """The collection config an anytraj-collected dataset records in its env_args, else None."""
    from anytraj.data.format import Dataset

    with Dataset(dataset) as ds:
        return _collect_config_of(ds.env_args)


def _collect_config_of(env_args: dict[str, Any]) -> dict[str, Any] | None:
    from anytraj.envs.collect import CollectConfig

    recorded = env_args.get("collect")
    if not isinstance(recorded, dict):
        return None
    try:  # through the dataclass: fields added since (with their defaults) fingerprint alike
        return dataclasses.asdict(dataclass_from_dict(CollectConfig, recorded, check_types=False))
    except (TypeError, ValueError):
        return None


def _recorded_composition(dataset: Path) -> dict[str, Any] | None:
    """For a dataset merged from anytraj-collected ones (`data.compose`): their collection configs, in
    order (deterministic, so the same on every machine), else None."""
    from anytraj.data.format import Dataset

    with Dataset(dataset) as ds:
        parts = ds.env_args.get("composed_from")
    if not isinstance(parts, list) or not parts:
        return None
    configs = [_collect_config_of(p.get("env_args", {})) if isinstance(p, dict) else None for p in parts]
    return None if any(c is None for c in configs) else {"composed_from": configs}


def _recorded_annotate_config(sidecar: Path, dataset: Path, bench: BenchmarkConfig) -> dict[str, Any] | None:
    """The annotation config a sidecar written by `anytraj annotate` records, in the benchmark's terms
    (tracker parameters as `benchmark_tracker_params` records them), else None. Every view of the
    dataset recorded by name counts as "every view" (views=None), as the benchmark asks."""
    import h5py

    from anytraj.data.format import Dataset
    from anytraj.tracking.annotate import AnnotateConfig
    from anytraj.tracking.registry import TRACKERS, make_tracker
    from anytraj.tracking.sampling import SamplingConfig

    try:
        with h5py.File(sidecar, "r") as f:
            attrs = dict(f.attrs)
        tracker = str(attrs["tracker"])
        params = json.loads(attrs["tracker_params"])
        if tracker in TRACKERS:
            params = TRACKERS[tracker].recorded_params(params)
        run_params, recorded_params = benchmark_tracker_params(bench)
        if tracker != bench.tracker or params != make_tracker(tracker, **run_params).params():
            return None  # other tracker parameters: not what the benchmark would make
        views = json.loads(attrs["views"])
        with Dataset(dataset) as ds:
            views = None if views == ds.views() else views
        cfg = AnnotateConfig(
            tracker=tracker,
            tracker_params=recorded_params,
            views=views,
            seed=int(attrs["seed"]),
            sampling=dataclass_from_dict(SamplingConfig, json.loads(attrs["sampling"])),
        )
    except (OSError, KeyError, ValueError, TypeError):
        return None
    return json.loads(json.dumps(dataclasses.asdict(cfg)))


def video_tasks(cfg: BenchmarkConfig, subset: str, evaluated: list[str] | None = None) -> list[str]:
    """The tasks whose videos a stage of `UpstreamStage.videos` `subset` trains on: the evaluated ones (`evaluated`,
    when already resolved), or the given dataset's others."""
    from anytraj.data.format import Dataset

    evaluated = cfg.task_list() if evaluated is None else evaluated
    if subset == "evaluated":
        return evaluated
    if cfg.dataset is None:
        raise ValueError(
            "a stage on other tasks' videos (the videos ablation) needs --dataset: a dataset holding "
            "videos of tasks besides the evaluated ones (e.g. `anytraj cross-embodiment` makes one)"
        )
    with Dataset(cfg.dataset) as ds:
        others = sorted({str(ds.attrs(d)["task"]) for d in ds.demo_names} - set(evaluated))
    if not others:
        raise ValueError(
            f"{cfg.dataset}: holds no tasks besides the evaluated {evaluated}: the videos ablation has "
            "no other videos to train on"
        )
    return others
