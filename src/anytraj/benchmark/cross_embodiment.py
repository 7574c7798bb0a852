"""`anytraj cross-embodiment`: the paper's robot-to-robot experiment (section 4.2) as one command.

Action-free videos of one arm (the source, Panda: 160 per task) and a few action-labeled
demonstrations of another (the target, UR5e: 10), evaluated on the target arm:

  bc                BC on the target's labeled demonstrations
  atm_own_videos    ATM whose track transformer saw only the target's videos (its 10 demonstrations + 1)
  atm_other_videos  ATM whose track transformer saw only the source arm's videos
  atm               ATM whose track transformer saw both

Every policy trains on the same target demonstrations; only the videos behind the track transformer
differ, so the table answers "do another embodiment's videos help?". The instruction is the task's,
the same for both arms (robosuite task ids `<Task>-<Robot>`).

Steps (each cached and resumable in the run folder): collect the source videos and the target
demonstrations with the scripted experts, merge them (`data.compose`), then the shared benchmark:
`benchmark --dataset <merged> --tasks <Task>-<target> --methods atm,bc --ablations videos`.

`bc` and `atm_own_videos` never read the source's videos, so they are the same in every experiment with
this target: with `baselines` (the results folder of one with another source, e.g. the Panda one) an
experiment trains only `atm` and shows those two from there, checked to share its target data and protocol.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from anytraj.atomic import write_bytes_atomic
from anytraj.benchmark.config import BenchmarkConfig, benchmark_config
from anytraj.benchmark.pipeline import check_device, run_benchmark, upstream_stages
from anytraj.data.compose import merge_datasets
from anytraj.envs.collect import CollectConfig, collect, splits_for
from anytraj.envs.robosuite.tasks import ROBOTS, TASK_INSTRUCTIONS, VIEW_ONLY_EMBODIMENTS
from anytraj.policies.ablations import experiment_methods

ENV = "robosuite"


@dataclass
class CrossEmbodimentConfig:
    task: str = "Lift"  # a robosuite task with scripted experts on both arms
    source: str = "Panda"  # the arm of the action-free videos, or "GripperOnly" (the Panda drawn as a lone gripper)
    target: str = "UR5e"  # the arm of the labeled demonstrations, and of the evaluation
    source_videos: int = 160  # action-free training videos of the source arm (paper: 160)
    labeled: int = 10  # labeled target demonstrations (paper: 10)
    # Held-out target episodes (never trained on): the track transformers' validation, the policies' held-out action
    # error and, by the converge rule, their checkpoint selection. 1: the committed Lift experiment's.
    held_out_target: int = 1
    preset: str = "cpu"  # the benchmark's scale (training lengths, image size, evaluation episodes)
    seeds: int = 2
    benchmark: dict[str, Any] = field(default_factory=dict)  # further BenchmarkConfig overrides (--set)
    baselines: str | None = None  # results folder of this experiment with another source: its source-free methods

    def __post_init__(self) -> None:
        if self.task not in TASK_INSTRUCTIONS:
            raise ValueError(f"task {self.task!r}: expected one of {sorted(TASK_INSTRUCTIONS)}")
        if self.source not in (*ROBOTS, *VIEW_ONLY_EMBODIMENTS):
            raise ValueError(f"source {self.source!r}: expected one of {[*ROBOTS, *VIEW_ONLY_EMBODIMENTS]}")
        if self.target not in ROBOTS:  # the evaluated arm must be one a policy can act with as drawn
            raise ValueError(f"target arm {self.target!r}: expected one of {list(ROBOTS)}")
        if self.source == self.target:
            raise ValueError(f"source and target are both {self.source}: the experiment needs two arms")
        for name in ("source_videos", "labeled", "seeds", "held_out_target"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")

    @property
    def target_task(self) -> str:
        return f"{self.task}-{self.target}"

    @property
    def source_task(self) -> str:
        return f"{self.task}-{self.source}"


def _episodes_for(action_free_train: int, valid_fraction: float = 0.1) -> int:
    """The episodes to collect (none labeled) so that `action_free_train` remain after the held-out share."""
    n = action_free_train
    while True:
        cfg = CollectConfig(
            tasks=["Lift-Panda"], episodes_per_task=n, labeled_per_task=0, valid_fraction=valid_fraction, env_name=ENV
        )
        if len(splits_for(cfg)["train"]) >= action_free_train:
            return n
        n += 1


def collect_configs(cfg: CrossEmbodimentConfig) -> tuple[CollectConfig, CollectConfig]:
    """(source videos, target demonstrations): the target gets its labeled demonstrations plus one action-free
    training video and `held_out_target` held-out episodes (the track transformers' validation, the offline
    errors)."""
    bench = benchmark_config(cfg.preset, **cfg.benchmark)
    common = {"image_size": bench.image_size, "seed": bench.collect_seed, "env_name": ENV}
    source = CollectConfig(
        tasks=[cfg.source_task], episodes_per_task=_episodes_for(cfg.source_videos), labeled_per_task=0, **common
    )
    held_out = cfg.held_out_target
    # one held out: the collection's default share (the committed experiment's dataset); more: exactly that many
    share = {} if held_out == 1 else {"valid_fraction": held_out / (held_out + 1)}
    target = CollectConfig(
        tasks=[cfg.target_task],
        episodes_per_task=cfg.labeled + 1 + held_out,
        labeled_per_task=cfg.labeled,
        **share,
        **common,
    )
    return source, target


def _collected(path: Path, collect_cfg: CollectConfig, workers: int, progress: bool) -> Path:
    """`path` collected with `collect_cfg` (resumed when interrupted; made again if another config made it)."""
    from anytraj.data.format import Dataset

    if path.exists():
        with Dataset(path) as ds:
            if ds.env_args.get("collect") == json_ready(dataclasses.asdict(collect_cfg)):
                return path
        path.unlink()
    collect(path, collect_cfg, workers=workers, progress=progress)
    return path


def json_ready(value: Any) -> Any:
    import json

    return json.loads(json.dumps(value))


# The experiment's methods, as the plug-in whose claim it tests declares them (policies/atm/__init__.py). Its
# source-free methods read none of the source's videos (e.g. the target's labeled demonstrations alone): with the
# same target data and protocol they are the same computation in every experiment, whatever the source.
EXPERIMENT = "cross_embodiment"
# Benchmark settings that may differ between two experiments whose source-free methods are the same.
_NOT_SHARED = ("dataset", "results", "workers", "methods", "ablations")


def run_cross_embodiment(
    cfg: CrossEmbodimentConfig,
    out: str | Path,
    results: str | Path | None = None,
    workers: int = 1,
    command: str = "",
    progress: bool = True,
    device: str | None = None,
) -> dict:
    """Collect, merge, and run the four methods on the target arm (with `cfg.baselines`: `atm`, and the
    baselines' source-free methods shown beside it); returns the results dict written to results.json.
    `device`: where the training stages run (`run_benchmark`'s)."""
    check_device(device)  # before the collection
    out = Path(out)
    data = out / "data"
    merged = data / f"{cfg.task}-{cfg.target}+{cfg.source}-videos.h5"
    bench = experiment_benchmark_config(cfg, merged, results, workers)
    baselines = load_baselines(cfg, bench) if cfg.baselines else None  # a bad folder fails before anything runs
    source_cfg, target_cfg = collect_configs(cfg)
    source = _collected(data / f"{cfg.source_task}.h5", source_cfg, workers, progress)
    target = _collected(data / f"{cfg.target_task}.h5", target_cfg, workers, progress)
    if not merged.exists() or merged.stat().st_mtime < max(source.stat().st_mtime, target.stat().st_mtime):
        merge_datasets([target, source], merged, progress=progress)
    run_benchmark(bench, out / "benchmark", command=command, progress=progress, device=device)
    store = Path(bench.results) if bench.results else None
    stages = [s for s in ATTENTION_STAGES if s in upstream_stages(bench)]
    figures = write_attention_maps(cfg, merged, out / "benchmark", store, stages)
    if baselines is not None:
        figures += _baseline_attention(baselines, Path(cfg.baselines), out / "benchmark", store)
    name = f"cross-embodiment, {cfg.task}: {cfg.source} videos, {cfg.target} demonstrations"
    folders = [out / "benchmark"] + ([store] if store else [])
    experiment = json_ready(dataclasses.asdict(cfg))
    return _with_figures(figures, folders, name, experiment, baselines)


def experiment_benchmark_config(
    cfg: CrossEmbodimentConfig, merged: Path, results: str | Path | None = None, workers: int = 1
) -> BenchmarkConfig:
    """The shared benchmark's configuration for the merged dataset: the four methods on the target task
    (only `atm` when the experiment takes the others from its baselines)."""
    # Exact ray-cast tracks: no result of this experiment predates them (the mw10 benchmark keeps its pixel ones).
    declared = experiment_methods(EXPERIMENT)
    methods, ablations = declared.trained_beside_reused, ()
    if not cfg.baselines:
        methods, ablations = declared.methods, declared.ablations
    return benchmark_config(
        cfg.preset,
        **{
            "tracker_params": {"geometry": "ray"},
            **cfg.benchmark,
            "env": ENV,
            "dataset": str(merged),
            "tasks": cfg.target_task,
            "methods": list(methods),
            "ablations": list(ablations),
            "labeled_per_task": cfg.labeled,
            "seeds": cfg.seeds,
            "workers": workers,
            "results": str(results) if results else None,
        },
    )


def load_baselines(cfg: CrossEmbodimentConfig, bench: BenchmarkConfig) -> dict:
    """The results.json of `cfg.baselines`, checked to be this experiment with another source: the same task,
    target and benchmark settings (so the same target data, training budget and evaluation), with finished
    entries of every source-free method the experiment declares."""
    import json

    source_free = experiment_methods(EXPERIMENT).source_free
    folder = Path(cfg.baselines)
    path = folder / "results.json"
    if not path.is_file():
        raise FileNotFoundError(
            f"baselines {folder}: no results.json (expected the results folder of a "
            "cross-embodiment run with another source, e.g. docs/results/cross_embodiment)"
        )
    theirs = json.loads(path.read_text())
    experiment = theirs.get("experiment")
    if experiment is None or not str(theirs.get("name", "")).startswith("cross-embodiment"):
        raise ValueError(f"{path}: not the results of a finished `anytraj cross-embodiment` run")
    same = {
        "task": cfg.task,
        "target": cfg.target,
        "labeled": cfg.labeled,
        "preset": cfg.preset,
        "seeds": cfg.seeds,
        "held_out_target": cfg.held_out_target,
    }
    defaults = {"held_out_target": 1}  # a field the recorded experiment lacks came later: it had the default
    differ = {
        k: (experiment.get(k, defaults.get(k)), v) for k, v in same.items() if experiment.get(k, defaults.get(k)) != v
    }
    ours, recorded = json_ready(bench.to_dict()), theirs.get("config") or {}
    # a field that results.json lacks came later: that run had its default
    recorded = {**json_ready(dataclasses.asdict(BenchmarkConfig())), **recorded}
    differ |= {
        k: (recorded.get(k), ours.get(k))
        for k in sorted(set(ours) | set(recorded))
        if k not in _NOT_SHARED and recorded.get(k) != ours.get(k)
    }
    if differ:
        found = ", ".join(f"{k}: {a!r} there, {b!r} here" for k, (a, b) in differ.items())
        raise ValueError(f"{path}: another experiment ({found}); its {', '.join(source_free)} would not be this one's")
    if experiment.get("source") == cfg.source:
        raise ValueError(f"{path}: the same source ({cfg.source}); the baselines come from another source's run")
    methods = theirs.get("methods") or {}
    short = [m for m in source_free if len((methods.get(m) or {}).get("seeds") or {}) < cfg.seeds]
    if short:
        raise ValueError(
            f"{path}: fewer than {cfg.seeds} finished seeds of {short}; run that experiment to the end first"
        )
    return theirs


def _with_figures(
    figures: list[dict[str, str]], folders: list[Path], name: str, experiment: dict, baselines: dict | None = None
) -> dict:
    """The benchmark's results and report in each folder again, with the attention maps in them, the
    experiment's name as the report's title, its settings, and the baselines' methods when it has them."""
    import json

    from anytraj.atomic import write_json_atomic
    from anytraj.benchmark.report import write_report

    for folder in folders:
        written = json.loads((folder / "results.json").read_text())  # its own video links
        written |= {"figures": figures, "name": name, "experiment": experiment}
        if baselines is not None:
            written = with_baselines(written, baselines, Path(experiment["baselines"]), folder)
        write_json_atomic(folder / "results.json", written)
        write_report(written, folder)
    return written  # the last folder's: the results folder's when there is one


def with_baselines(results: dict, baselines: dict, baselines_folder: Path, folder: Path) -> dict:
    """`results` with the source-free methods of `baselines` (read from `baselines_folder`) after its own
    methods, their video links made relative to `folder`, and a note saying where they come from."""
    import copy
    import os

    results = copy.deepcopy(results)
    source = baselines["experiment"]["source"]
    source_free = experiment_methods(EXPERIMENT).source_free
    for method in source_free:
        entry = copy.deepcopy(baselines["methods"][method])
        entry["description"] += (
            f" (from the {source} experiment, {baselines_folder}: it reads none of the source videos)"
        )
        entry["reused_from"] = str(baselines_folder)
        for seed in entry["seeds"].values():
            seed["videos"] = [
                os.path.relpath(baselines_folder.resolve() / v, folder.resolve()) for v in seed.get("videos", [])
            ]
        results["methods"][method] = entry
        if method in (baselines.get("offline_action_mse") or {}):
            results.setdefault("offline_action_mse", {})[method] = baselines["offline_action_mse"][method]
    results["notes"] = [
        *(results.get("notes") or []),
        f"{' and '.join(source_free)} are the {source} experiment's ({baselines_folder}), not "
        "trained again: they read none of the source videos, and that experiment has this one's task, "
        "target demonstrations, training budget and evaluation (checked on its results.json).",
    ]
    return results


# The three track transformers of the experiment, by what they saw (the paper's appendix compares their attention).
ATTENTION_STAGES = {
    "track_transformer_own_videos": "the target arm's videos only",
    "track_transformer_other_videos": "the source's videos only",
    "track_transformer": "both",
}


ATTENTION_FRAMES = 4  # frames of the first held-out target episode in each figure, evenly spaced
ATTENTION_EVERY = 8  # every 8th frame of every held-out target episode in the focus measures


def write_attention_maps(
    cfg: CrossEmbodimentConfig, dataset: Path, run: Path, results: Path | None, stages: list[str] | None = None
) -> list[dict[str, str]]:
    """Each track transformer's attention (last layer, heads and points averaged) on the same frames of a
    held-out target episode, as `attention_<stage>.png` (a row per frame), and how focused it is over every
    held-out target episode (`viz.attention.attention_focus`), as a table in `attention.md` and in
    `attention_focus.json`; in the run folder and the results folder, when there is one. Returns the figures
    as report figures (title, caption, path). `stages`: those of ATTENTION_STAGES the run trained (default: all)."""
    from anytraj.atomic import write_json_atomic, write_text_atomic
    from anytraj.benchmark.pipeline import upstream_checkpoint
    from anytraj.data.format import Dataset
    from anytraj.viz.attention import attention_figure, attention_focus

    with Dataset(dataset) as ds:
        held_out = [d for d in ds.mask("valid") if ds.attrs(d)["task"] == cfg.target_task]
        episode = held_out[0] if held_out else next(d for d in ds.demo_names if ds.attrs(d)["task"] == cfg.target_task)
        T = ds.length(episode)
    frames = sorted({(2 * i + 1) * T // (2 * ATTENTION_FRAMES) for i in range(ATTENTION_FRAMES)})
    shown = ", ".join(map(str, frames))
    lines = [
        f"# Attention of the track transformers ({cfg.task}: {cfg.source} videos -> {cfg.target})",
        "",
        f"Held-out {cfg.target} episode {episode}, frames {shown} (a row each): the last layer's attention from "
        "the track tokens to the image patches, heads and points averaged (`anytraj viz attention`). The paper's "
        "appendix finds it focused on the arm and the objects with the extra videos, dispersed without.",
        "",
    ]
    figures, focus = [], {}
    for stage in stages if stages is not None else ATTENTION_STAGES:
        saw = ATTENTION_STAGES[stage]
        checkpoint = upstream_checkpoint(run, stage)
        png, description = attention_figure(checkpoint, dataset, episode, run / f"attention_{stage}.png", frame=frames)
        focus[stage] = attention_focus(checkpoint, dataset, held_out or [episode], every=ATTENTION_EVERY)
        focus[stage]["checkpoint"] = stage  # not a path of the machine that ran it
        lines += [f"## {stage}: trained on {saw}", "", description, "", f"![{stage}]({png.name})", ""]
        figures.append(
            {
                "title": f"Attention: {stage} (trained on {saw})",
                "path": png.name,
                "caption": f"Held-out {cfg.target} episode {episode}, frames {shown}. {description}",
            }
        )
        if results is not None:
            write_bytes_atomic(results / png.name, png.read_bytes())
    lines += _focus_table(focus, cfg)
    text = "\n".join(lines)
    for folder in [run] + ([results] if results is not None else []):
        write_text_atomic(folder / "attention.md", text)
        write_json_atomic(folder / "attention_focus.json", focus)
    return figures


def _focus_table(focus: dict[str, dict], cfg: CrossEmbodimentConfig) -> list[str]:
    """attention.md's table: each track transformer's focus measures, averaged over views and frames."""
    if not focus:
        return []
    any_stage = next(iter(focus.values()))
    n = len(any_stage["episodes"])
    lines = [
        "## How focused, over every held-out target episode",
        "",
        f"Every {any_stage['every']}th frame of the {n} held-out {cfg.target} episode{'s' * (n > 1)} "
        f"({any_stage['frames']} frames, each view), the last layer (`viz.attention.attention_focus`). Entropy of "
        "the attention's spread over the patches, divided by that of a uniform spread: 1 = dispersed evenly, "
        "lower = focused. Top 10 %: the share of it on the tenth of the patches it attends most.",
        "",
        "| track transformer | trained on | on the image | entropy | top 10 % |",
        "|---|---|---:|---:|---:|",
    ]
    for stage, measured in focus.items():
        m = measured["mean"]
        lines.append(
            f"| {stage} | {ATTENTION_STAGES[stage]} | {m['image_share']:.0%} | {m['entropy']:.3f} | "
            f"{m['top10_share']:.0%} |"
        )
    return [*lines, ""]


def _baseline_attention(baselines: dict, folder: Path, run: Path, results: Path | None) -> list[dict[str, str]]:
    """The baselines' attention map of the track transformer on the target's own videos (the same one this
    experiment would train), copied beside this experiment's, as a report figure; none when they have none."""
    figures = []
    for figure in baselines.get("figures") or []:
        if figure["path"] != "attention_track_transformer_own_videos.png" or not (folder / figure["path"]).is_file():
            continue
        for where in [run] + ([results] if results is not None else []):
            write_bytes_atomic(where / figure["path"], (folder / figure["path"]).read_bytes())
        figures.append(
            {
                **figure,
                "caption": f"{figure['caption']} From {folder}: no source videos, so the same track transformer.",
            }
        )
    return figures
