"""The paper's experiment as one command (`anytraj benchmark`).

collect (expert episodes: `labeled_per_task` with actions, the rest action-free) -> annotate
(sim tracks) -> train the track transformer on every episode's video -> its held-out track
error -> per seed: train ATM and BC on the labeled episodes, evaluate each in closed loop ->
results.json + report.md + report.html. Ablations add policy variants (and, for image masking,
a second track transformer) that reuse every cached stage they share with the main methods.

Run folder:
    stages/                     one record per finished stage (see stages.py)
    data/<suite>.h5             the collected dataset + its .tracks.h5 sidecar (unless --dataset)
    track_transformer/          best/ last/ resume/ metrics.jsonl  (track_transformer_nomask/ for the ablation)
    track_eval.json             held-out track prediction error vs "points stay still"
    policies/seed<S>/<method>/  policy run folders (last/ is evaluated)
    evals/seed<S>/<method>.json closed-loop results (+ <method>_videos/ for seed 0)
    evals/seed<S>/<method>.offline.json   held-out action error vs the expert (eval-offline)
    results.json, report.md, report.html, success.png
"""

from __future__ import annotations

import dataclasses
import json
import platform
from dataclasses import dataclass, field
from datetime import date
from importlib import metadata
from pathlib import Path
from typing import Any

from anytraj.benchmark.stages import StageRunner
from anytraj.config_io import dataclass_from_dict, write_json_atomic

ABLATIONS = ("labeled", "track_length", "masking", "fusion")


@dataclass
class BenchmarkConfig:
    """Every knob of the benchmark; `to_dict()` goes into results.json."""

    # -- tasks and data --
    suite: str = "mw10"
    # Comma-separated Meta-World tasks; replaces the suite when set.
    tasks: str | None = None
    # An existing dataset (with or without its .tracks.h5 sidecar) instead of collecting one.
    dataset: str | None = None
    # Expert episodes per task: labeled_per_task keep their actions, the rest are action-free (paper: 10 + 50).
    episodes_per_task: int = 60
    labeled_per_task: int = 10
    image_size: int = 128
    collect_seed: int = 0
    tracker: str = "sim"

    # -- track transformer (trained once, seed 0, on every episode's video) --
    tracks_preset: str = "small"
    tracks_epochs: int = 2
    # Optimizer steps; replaces tracks_epochs when set.
    tracks_max_steps: int | None = None
    tracks_batch_size: int = 64
    tracks_lr: float = 5e-4
    tracks_warmup_epochs: float = 0.1
    # Query frames this far apart in the held-out track evaluation.
    track_eval_stride: int = 8

    # -- policies (ATM, BC and the ablation variants; one run per seed) --
    policy_preset: str = "small"
    # 600 x 32 = ~2 passes over mw10's 100 labeled episodes: ~6 min per policy here (49 samples/s);
    # with two policies per seed and 15 min per 200-episode evaluation, a seed costs ~45 min.
    policy_max_steps: int = 600
    policy_batch_size: int = 32
    policy_lr: float = 5e-4

    # -- closed-loop evaluation --
    seeds: int = 3
    eval_episodes: int = 20
    horizon: int = 200
    # Rollout videos per task, saved for seed 0 only.
    videos: int = 1

    # -- ablations (paper section 4.3) --
    ablations: list[str] = field(default_factory=list)
    # Labeled demos per task of the "labeled" ablation (ATM and BC each).
    ablation_labeled: list[int] = field(default_factory=lambda: [5])
    # Track lengths given to the policy in the "track_length" ablation.
    ablation_track_lengths: list[int] = field(default_factory=lambda: [4, 8])

    # Worker processes for collection, annotation and evaluation.
    workers: int = 2

    def __post_init__(self) -> None:
        unknown = sorted(set(self.ablations) - set(ABLATIONS))
        if unknown:
            raise ValueError(f"unknown ablation(s) {unknown}; expected some of {list(ABLATIONS)}")
        for name in ("episodes_per_task", "seeds", "eval_episodes", "horizon", "policy_max_steps", "workers"):
            if getattr(self, name) <= 0:
                raise ValueError(f"BenchmarkConfig.{name} must be > 0, got {getattr(self, name)}")
        if not 0 < self.labeled_per_task <= self.episodes_per_task:
            raise ValueError(
                f"labeled_per_task must be in 1..episodes_per_task ({self.episodes_per_task}), got {self.labeled_per_task}"
            )

    def task_list(self) -> list[str]:
        from anytraj.envs.tasks import resolve_tasks

        return resolve_tasks(self.suite, self.tasks)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


# Scales. "cpu" (the defaults) is what fits this 2-core machine for mw10; "demo" is `make demo`'s
# whole pipeline on mw3 in ~15 minutes; "tiny" is the end-to-end test (seconds per stage, numbers
# meaningless); "paper" is the paper's training lengths, for a GPU machine.
PRESETS: dict[str, dict[str, Any]] = {
    "cpu": {},
    "demo": {
        "suite": "mw3",
        "episodes_per_task": 20,
        "tracks_max_steps": 400,
        "tracks_batch_size": 32,
        "tracks_warmup_epochs": 0.0,
        "policy_max_steps": 200,
        "seeds": 1,
        "eval_episodes": 10,
        "videos": 1,
    },
    "tiny": {
        "tasks": "reach,button-press-topdown",
        "episodes_per_task": 3,
        "labeled_per_task": 2,
        "image_size": 64,
        "tracks_max_steps": 2,
        "tracks_batch_size": 4,
        "tracks_warmup_epochs": 0.0,
        "track_eval_stride": 16,
        "policy_max_steps": 2,
        "policy_batch_size": 4,
        "seeds": 2,
        "eval_episodes": 1,
        "horizon": 5,
        "videos": 1,
        "ablation_labeled": [1],
        "ablation_track_lengths": [4],
        "workers": 1,
    },
    "paper": {
        "tracks_preset": "paper",
        "tracks_epochs": 100,
        "tracks_lr": 1e-4,
        "tracks_warmup_epochs": 5.0,
        "policy_preset": "paper",
        "policy_max_steps": 15_000,
        "policy_batch_size": 64,
        "eval_episodes": 50,
    },
}


def benchmark_config(preset: str = "cpu", **overrides: Any) -> BenchmarkConfig:
    """A scale preset with `overrides` applied, e.g. `benchmark_config("demo", seeds=2)`."""
    if preset not in PRESETS:
        raise ValueError(f"unknown benchmark preset {preset!r}; presets: {sorted(PRESETS)}")
    return dataclass_from_dict(BenchmarkConfig, {**PRESETS[preset], **overrides})


@dataclass(frozen=True)
class Method:
    """One policy variant: its name in results.json and how it differs from ATM."""

    name: str
    description: str
    bc: bool = False
    policy_overrides: tuple[tuple[str, Any], ...] = ()
    labeled_per_task: int | None = None  # None: the benchmark's labeled_per_task
    track_model: str = "track_transformer"  # folder of the track transformer it uses

    def stage_config(self, cfg: BenchmarkConfig) -> dict[str, Any]:
        from anytraj.models.configuration_track_policy import policy_config_from_preset

        # the resolved model config: a changed preset default re-runs the stage like a changed flag
        model = policy_config_from_preset(cfg.policy_preset, bc_mode=self.bc, **dict(self.policy_overrides))
        return {"method": self.name, "model": model.to_dict(), "bc": self.bc, "policy_overrides": dict(self.policy_overrides),
                "labeled_per_task": self.labeled_per_task or cfg.labeled_per_task,
                "track_model": None if self.bc else self.track_model, "preset": cfg.policy_preset,
                "max_steps": cfg.policy_max_steps, "batch_size": cfg.policy_batch_size, "lr": cfg.policy_lr}  # fmt: skip


def methods_for(cfg: BenchmarkConfig) -> list[Method]:
    """ATM and BC, then the variants of the requested ablations."""
    methods = [
        Method("atm", "ATM: track-guided policy (early + late fusion, track length 16)"),
        Method("bc", "BC: the same network, tracks zeroed, the instruction as input", bc=True),
    ]
    if "labeled" in cfg.ablations:
        for n in cfg.ablation_labeled:
            methods.append(Method(f"atm_labeled{n}", f"ATM with {n} labeled demos per task", labeled_per_task=n))
            methods.append(Method(f"bc_labeled{n}", f"BC with {n} labeled demos per task", bc=True, labeled_per_task=n))
    if "track_length" in cfg.ablations:
        for n in cfg.ablation_track_lengths:
            methods.append(Method(f"atm_track{n}", f"ATM given the first {n} of 16 track steps",
                                  policy_overrides=(("track_length", n),)))  # fmt: skip
    if "masking" in cfg.ablations:
        methods.append(Method("atm_nomask", "ATM whose track transformer was trained without image masking",
                              track_model="track_transformer_nomask"))  # fmt: skip
    if "fusion" in cfg.ablations:
        methods.append(Method("atm_early", "ATM, tracks only as spatial tokens (early fusion)",
                              policy_overrides=(("late_fusion", False),)))  # fmt: skip
        methods.append(Method("atm_late", "ATM, tracks only at the action head (late fusion)",
                              policy_overrides=(("early_fusion", False),)))  # fmt: skip
    return methods


def run_benchmark(cfg: BenchmarkConfig, out: str | Path, command: str = "", progress: bool = True) -> dict:
    """Run (or resume) every stage; returns the results dict also written to `out`/results.json."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / "benchmark.json", cfg.to_dict())
    runner = StageRunner(out)
    tasks = cfg.task_list()
    dataset, data_fp = _data_stages(cfg, out, runner, tasks, progress)

    methods = methods_for(cfg)
    track_fps = {"track_transformer": _track_stage(cfg, out, runner, dataset, data_fp, "track_transformer", progress)}
    if any(m.track_model == "track_transformer_nomask" for m in methods):
        track_fps["track_transformer_nomask"] = _track_stage(
            cfg, out, runner, dataset, data_fp, "track_transformer_nomask", progress, mask_ratio=0.0
        )
    _track_eval_stage(cfg, out, runner, dataset, track_fps["track_transformer"])

    # ATM vs BC over every seed first (a cut-short run still answers the main question), then the ablations
    runs = [(m, s) for m in methods for s in range(cfg.seeds)]
    runs.sort(key=lambda ms: (methods.index(ms[0]) >= 2, ms[1], methods.index(ms[0])))
    results = None
    for method, seed in runs:
        upstream = [data_fp] + ([] if method.bc else [track_fps[method.track_model]])
        train_fp = _policy_stage(cfg, out, runner, dataset, method, seed, upstream, progress)
        _eval_stage(cfg, out, runner, method, seed, tasks, train_fp, progress)
        _offline_stage(out, runner, dataset, method, seed, train_fp)
        results = write_results(cfg, out, runner, methods, command)  # a partial run still has a report
    return results


def _data_stages(
    cfg: BenchmarkConfig, out: Path, runner: StageRunner, tasks: list[str], progress: bool
) -> tuple[Path, str]:
    from anytraj.tracking.annotate import AnnotateConfig, annotate, sidecar_path

    if cfg.dataset:
        dataset = Path(cfg.dataset).resolve()
        if not dataset.is_file():
            raise FileNotFoundError(f"--dataset {dataset} does not exist")
        stat = dataset.stat()
        given = {"dataset": str(dataset), "bytes": stat.st_size, "mtime": stat.st_mtime}
        data_fp = runner.run("dataset", given, [], lambda resume: None)
    else:
        from anytraj.envs.collect import CollectConfig, collect

        dataset = out / "data" / f"{'tasks' if cfg.tasks else cfg.suite}.h5"
        collect_cfg = CollectConfig(tasks=tasks, episodes_per_task=cfg.episodes_per_task,
                                    labeled_per_task=cfg.labeled_per_task, image_size=cfg.image_size,
                                    seed=cfg.collect_seed)  # fmt: skip

        def run_collect(resume: bool) -> None:
            if not dataset.exists():  # else it was merged just before the interruption
                collect(dataset, collect_cfg, workers=cfg.workers, progress=progress)

        parts = dataset.with_name(dataset.name + ".parts")
        data_fp = runner.run("collect", dataclasses.asdict(collect_cfg), [dataset, parts], run_collect)

    sidecar = sidecar_path(dataset)
    if cfg.dataset and sidecar.exists() and not runner.record_path("annotate").exists():
        stat = sidecar.stat()  # an annotated dataset brought along: its tracks are taken as they are
        given = {"tracks": str(sidecar), "bytes": stat.st_size, "mtime": stat.st_mtime}
        return dataset, runner.run("tracks", given, [], lambda resume: None, upstream=[data_fp])
    annotate_cfg = AnnotateConfig(tracker=cfg.tracker)

    def run_annotate(resume: bool) -> None:
        if not sidecar.exists():
            annotate(dataset, annotate_cfg, workers=cfg.workers, progress=progress)

    parts = sidecar.with_name(sidecar.name + ".parts")
    config = json.loads(json.dumps(dataclasses.asdict(annotate_cfg)))
    return dataset, runner.run("annotate", config, [sidecar, parts], run_annotate, upstream=[data_fp])


def _track_stage(
    cfg: BenchmarkConfig,
    out: Path,
    runner: StageRunner,
    dataset: Path,
    data_fp: str,
    name: str,
    progress: bool,
    **model_overrides: Any,
) -> str:
    from anytraj.models.configuration_track_transformer import config_from_preset
    from anytraj.training.config import TrainConfig
    from anytraj.training.track_transformer import train_track_transformer

    run_dir = out / name
    train_cfg = TrainConfig(out_dir=str(run_dir), epochs=cfg.tracks_epochs, max_steps=cfg.tracks_max_steps,
                            batch_size=cfg.tracks_batch_size, lr=cfg.tracks_lr,
                            warmup_epochs=cfg.tracks_warmup_epochs, seed=0, progress=progress)  # fmt: skip
    model = config_from_preset(cfg.tracks_preset, **model_overrides).to_dict()  # preset defaults included
    config = {"preset": cfg.tracks_preset, "overrides": model_overrides, "model": model, "train": train_cfg.to_dict()}

    def run(resume: bool) -> None:
        resume = resume and (run_dir / "resume" / "training_state.pt").exists()
        train_track_transformer(dataset, train_cfg, preset=cfg.tracks_preset, model_overrides=model_overrides,
                                resume=resume)  # fmt: skip

    return runner.run(name, config, [run_dir], run, upstream=[data_fp])


def track_checkpoint(run_dir: Path) -> Path:
    """The best-validation checkpoint of a track transformer run; the last one when it had no validation split."""
    return run_dir / "best" if (run_dir / "best" / "model.safetensors").exists() else run_dir / "last"


def held_out_split(dataset: Path) -> str:
    """ "valid" when the dataset holds episodes out, else "all" (a dataset too small for it: tiny runs)."""
    from anytraj.data.format import Dataset

    with Dataset(dataset) as ds:
        return "valid" if "valid" in ds.splits() and ds.mask("valid") else "all"


def _track_eval_stage(cfg: BenchmarkConfig, out: Path, runner: StageRunner, dataset: Path, track_fp: str) -> None:
    from anytraj.data.format import Dataset
    from anytraj.evaluation.track_prediction import evaluate_track_model
    from anytraj.text.encoder import TextEncoderConfig, embed_instructions
    from anytraj.training.track_transformer import load_track_transformer, split_demos

    path = out / "track_eval.json"

    def run(resume: bool) -> None:
        checkpoint = track_checkpoint(out / "track_transformer")
        model, meta = load_track_transformer(checkpoint)
        split = held_out_split(dataset)
        with Dataset(dataset) as ds:
            demos = split_demos(ds, split)
            instructions = sorted({str(ds.attrs(d)["instruction"]) for d in demos})
        embeddings = embed_instructions(instructions, TextEncoderConfig(**meta["text_encoder"]))
        views = meta["dataset"]["views"]
        results = evaluate_track_model(model, dataset, demos, embeddings, views, stride=cfg.track_eval_stride)
        write_json_atomic(path, {"checkpoint": str(checkpoint), "split": split, "episodes": len(demos),
                                 "views": views, "results": results})  # fmt: skip

    runner.run("track_eval", {"stride": cfg.track_eval_stride}, [path], run, upstream=[track_fp])


def _policy_stage(
    cfg: BenchmarkConfig,
    out: Path,
    runner: StageRunner,
    dataset: Path,
    method: Method,
    seed: int,
    upstream: list[str],
    progress: bool,
) -> str:
    from anytraj.training.config import TrainConfig
    from anytraj.training.policy import train_policy

    run_dir = out / "policies" / f"seed{seed}" / method.name
    train_cfg = TrainConfig(out_dir=str(run_dir), max_steps=cfg.policy_max_steps, batch_size=cfg.policy_batch_size,
                            lr=cfg.policy_lr, warmup_epochs=0.0, grad_clip=100.0, weight_decay=1e-4, seed=seed,
                            progress=progress)  # fmt: skip

    def run(resume: bool) -> None:
        resume = resume and (run_dir / "resume" / "training_state.pt").exists()
        train_policy(dataset, train_cfg, tracks_ckpt=None if method.bc else track_checkpoint(out / method.track_model),
                     preset=cfg.policy_preset, bc=method.bc,
                     labeled_per_task=method.labeled_per_task or cfg.labeled_per_task,
                     model_overrides=dict(method.policy_overrides), resume=resume)  # fmt: skip

    config = {**method.stage_config(cfg), "seed": seed}
    return runner.run(f"seed{seed}/{method.name}/train", config, [run_dir], run, upstream=upstream)


def _eval_stage(
    cfg: BenchmarkConfig,
    out: Path,
    runner: StageRunner,
    method: Method,
    seed: int,
    tasks: list[str],
    train_fp: str,
    progress: bool,
) -> None:
    from anytraj.evaluation.rollout import EvalConfig, evaluate, format_results, write_results

    path = out / "evals" / f"seed{seed}" / f"{method.name}.json"
    videos = path.with_name(f"{method.name}_videos")
    eval_cfg = EvalConfig(tasks=tasks, episodes=cfg.eval_episodes, seed=seed, horizon=cfg.horizon,
                          videos=cfg.videos if seed == 0 else 0)  # fmt: skip

    def run(resume: bool) -> None:
        checkpoint = out / "policies" / f"seed{seed}" / method.name / "last"
        result = evaluate(checkpoint, eval_cfg, workers=cfg.workers, video_dir=videos, progress=progress)
        runner.log(f"{method.name}, seed {seed}:\n{format_results(result)}")
        write_results(result, path)

    runner.run(f"seed{seed}/{method.name}/eval", dataclasses.asdict(eval_cfg), [path, videos], run, upstream=[train_fp])


def _offline_stage(out: Path, runner: StageRunner, dataset: Path, method: Method, seed: int, train_fp: str) -> None:
    """Held-out action error against the expert (and, for ATM, with the tracks held still)."""
    from anytraj.evaluation.policy_offline import offline_action_errors

    path = out / "evals" / f"seed{seed}" / f"{method.name}.offline.json"
    split = held_out_split(dataset)

    def run(resume: bool) -> None:
        checkpoint = out / "policies" / f"seed{seed}" / method.name / "last"
        write_json_atomic(path, {"split": split, "errors": offline_action_errors(checkpoint, dataset, split)})

    runner.run(f"seed{seed}/{method.name}/offline", {"split": split}, [path], run, upstream=[train_fp])


def write_results(
    cfg: BenchmarkConfig, out: Path, runner: StageRunner, methods: list[Method], command: str = ""
) -> dict:
    """results.json from every finished evaluation under `out`, then report.md / report.html from it."""
    from anytraj.benchmark.report import write_report

    results: dict[str, Any] = {
        "name": out.name,
        "command": command,
        "date": date.today().isoformat(),
        "config": cfg.to_dict(),
        "versions": software_versions(),
        "methods": {},
        "track_prediction": None,
        "offline_action_mse": {},  # method -> seed -> {"split", "errors": {task | "all": {"mse", ...}}}
        "stages": runner.stage_times(),
    }
    finished = {r.name for r in runner.records}
    for method in methods:
        seeds = {}
        for seed in range(cfg.seeds):
            path = out / "evals" / f"seed{seed}" / f"{method.name}.json"
            if f"seed{seed}/{method.name}/eval" not in finished:
                continue  # not (yet) run with this configuration
            result = json.loads(path.read_text())
            tasks = {t: {"episodes": r["episodes"], "successes": r["successes"]} for t, r in result["tasks"].items()}
            videos = [
                str(Path(e["video"]).resolve().relative_to(out.resolve())) for e in result["episodes"] if e["video"]
            ]
            seeds[str(seed)] = {"tasks": tasks, "videos": videos}
        if seeds:
            results["methods"][method.name] = {"description": method.description, "seeds": seeds}
        offline = {}
        for seed in range(cfg.seeds):
            if f"seed{seed}/{method.name}/offline" in finished:
                offline[str(seed)] = json.loads(
                    (out / "evals" / f"seed{seed}" / f"{method.name}.offline.json").read_text()
                )
        if offline:
            results["offline_action_mse"][method.name] = offline
    track_eval = out / "track_eval.json"
    if track_eval.exists():
        results["track_prediction"] = json.loads(track_eval.read_text())["results"]
    write_json_atomic(out / "results.json", results)
    write_report(results, out)
    return results


def software_versions() -> dict[str, str]:
    versions = {"python": platform.python_version(), "platform": platform.platform()}
    for package in ("anytraj", "torch", "mujoco", "metaworld", "numpy", "h5py", "transformers"):
        try:
            versions[package] = metadata.version(package)
        except metadata.PackageNotFoundError:
            versions[package] = "not installed"
    return versions
