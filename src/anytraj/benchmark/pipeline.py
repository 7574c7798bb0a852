"""The paper's experiment as one command (`anytraj benchmark`).

collect (expert episodes: `labeled_per_task` with actions, the rest action-free) -> annotate
(sim tracks) -> the upstream stages the methods need (the track transformer, trained on every
episode's video, and its held-out track error) -> per method and seed: train the policy on the
labeled episodes, evaluate it in closed loop, and its held-out action error -> results.json +
report.md + report.html. Methods are data (benchmark/methods.py): any registered policy is one.
Ablations add variants (and, for image masking, a second track transformer) that reuse every
cached stage they share with the main methods.

Modules: the configuration and its presets in config.py, the graph in graph.py, the data steps in
data_steps.py, results.json and the report's assembly in results.py; here, the plan (every step of a
configuration, fingerprinted) and its run.

The stages form a graph whose fingerprints are computed before anything runs; a stage runs only
when something downstream needs it. Finished (method, seed) entries go to a results folder
(`results`, default: the run folder itself; see store.py): pointed at a committed one, the
benchmark skips what is there with the same fingerprint and only regenerates what new entries need.

Run folder:
    stages/                     one record per finished stage (see stages.py)
    data/<suite>.h5             the collected dataset + its .tracks.h5 sidecar (unless --dataset)
    track_transformer/          best/ last/ resume/ metrics.jsonl  (track_transformer_nomask/ for the ablation)
    track_eval.json             held-out track prediction error vs "points stay still"
    policies/seed<S>/<method>/  policy run folders (last/ is evaluated)
    evals/seed<S>/<method>.json closed-loop results (+ <method>_videos/ for seed 0)
    evals/seed<S>/<method>.offline.json   held-out action error vs the expert (eval-offline)
    entries/, upstream/         the results folder when `results` is not set (see store.py)
    results.json, report.md, report.html, success.png
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from collections.abc import Callable
from dataclasses import dataclass
from datetime import date
from pathlib import Path
from typing import Any, NamedTuple

from anytraj.atomic import copy_folder, write_json_atomic
from anytraj.benchmark.claims import claim
from anytraj.benchmark.config import (
    BenchmarkConfig,
    early_stop_fields,
    given_checkpoint,
    given_fields,
    stage_budget,
    with_precision,
)
from anytraj.benchmark.data_steps import data_steps, video_tasks
from anytraj.benchmark.graph import Graph, Step
from anytraj.benchmark.methods import Method, methods_for
from anytraj.benchmark.results import given_stage, software_versions, training_summary, write_results
from anytraj.benchmark.stages import StageRunner, fingerprint
from anytraj.benchmark.store import MAX_STORED_CHECKPOINT_BYTES, ResultsStore
from anytraj.config_io import dataclass_from_dict
from anytraj.policies.upstream import UpstreamRun, registered_upstream, upstream_stage
from anytraj.training.distributed import TRAINING_DEVICES, pinned_device
from anytraj.training.precision import pinned_precision
from anytraj.workers import check_backend, map_graph

# ---------------------------------------------------------------------------------------------
# The plan


@dataclass(frozen=True)
class PlanContext:
    """What every step of one plan shares, resolved once: the configuration, the run and results folders, the
    evaluated tasks, the dataset with its data step and held-out split."""

    cfg: BenchmarkConfig
    out: Path
    store: ResultsStore
    tasks: list[str]
    dataset: Path
    data: Step
    split: str
    progress: bool = True
    log: Callable[[str], None] = print


class Branch(NamedTuple):
    """One (method, seed): its training, closed-loop evaluation and held-out action error."""

    method: Method
    seed: int
    train: Step
    evaluation: Step
    offline: Step


@dataclass
class Plan:
    """Every step of a benchmark, with its fingerprint, before anything runs."""

    methods: list[Method]
    dataset: Path
    data: Step
    split: str
    upstream: dict[str, Step]  # stage name -> step
    evaluations: dict[str, Step]  # name -> the held-out evaluation a trained upstream stage declares
    runs: list[Branch]  # in run order
    protocol: str
    context: PlanContext

    def branch(self, method: str, seed: int) -> Branch:
        return next(b for b in self.runs if b.method.name == method and b.seed == seed)


def upstream_stages(cfg: BenchmarkConfig) -> list[str]:
    """The upstream stages (track transformers, video models, ...) that `cfg`'s methods need, in first-use order."""
    needs = (m.upstream_stages(cfg.policy_preset, cfg.policy_overrides).values() for m in methods_for(cfg))
    return list(dict.fromkeys(s for stages in needs for s in stages))


def plan_benchmark(
    cfg: BenchmarkConfig, out: str | Path, store: ResultsStore | None = None, progress: bool = True, log=print
) -> Plan:
    """The stage graph of `cfg` under run folder `out` (nothing runs, nothing is written)."""
    out = Path(out)
    store = store or ResultsStore(cfg.results or out)
    tasks = cfg.task_list()
    methods = methods_for(cfg)
    stages = upstream_stages(cfg)
    # The annotated dataset is every method's data step (so a method's fingerprints do not depend on which
    # others run beside it); only a benchmark given a trained stage (e.g. its track transformer), with no
    # other stage trained on tracks, skips the annotation.
    trained_on_tracks = [s for s in stages if upstream_stage(s).reads_tracks and not given_checkpoint(cfg, s)]
    with_tracks = not given_fields(cfg) or bool(trained_on_tracks)
    dataset, data, split = data_steps(cfg, out, tasks, progress, with_tracks=with_tracks)
    ctx = PlanContext(cfg, out, store, tasks, dataset, data, split, progress, log)
    if cfg.converges and split == "all":
        raise ValueError(
            f"budget 'converge' chooses checkpoints on held-out episodes, and {dataset} has no "
            "'valid' split: collect at least 2 action-free episodes per task (episodes_per_task - "
            "labeled_per_task >= 2), or give a dataset with mask/valid"
        )
    upstream: dict[str, Step] = {}
    for stage in stages:
        upstream[stage] = _upstream_step(ctx, stage)
    evaluations = {}  # the held-out evaluations the trained stages declare (the track transformer's track error)
    for stage, step in upstream.items():
        if upstream_stage(stage).evaluation is not None and not given_checkpoint(cfg, stage):
            evaluation = _evaluation_step(ctx, step)
            evaluations[evaluation.name] = evaluation
    # The main methods over every seed first (a cut-short run still answers the main question), then the ablations
    main = len(cfg.methods)
    order = [(m, s) for m in methods for s in range(cfg.seeds)]
    order.sort(key=lambda ms: (methods.index(ms[0]) >= main, ms[1], methods.index(ms[0])))
    runs = []
    for method, seed in order:
        train = _policy_step(ctx, upstream, method, seed)
        runs.append(
            Branch(method, seed, train, _eval_step(ctx, method, seed, train), _offline_step(ctx, method, seed, train))
        )
    return Plan(methods, dataset, data, split, upstream, evaluations, runs, protocol_fingerprint(ctx), ctx)


def run_benchmark(
    cfg: BenchmarkConfig,
    out: str | Path,
    command: str = "",
    progress: bool = True,
    backend: str = "local",
    ray_address: str | None = None,
    device: str | None = None,
) -> dict:
    """Run (or resume) what the methods need; returns the results dict also written to results.json.

    device: where the training stages run, "cpu" or "cuda" (None: CUDA where torch sees one, else CPU). Not part of
    any fingerprint (like the CPU kind: where a stage ran, not what it is). With Ray, "cuda" makes every training
    task (upstream stages, (method, seed) branches) ask for one GPU, so the cluster's GPUs decide how many train
    at once; without it Ray tasks see no GPU.

    backend "ray": the data step runs here, then the stage graph as Ray tasks (`map_graph`): each upstream stage
    and held-out evaluation, and each (method, seed) branch (training, evaluation, held-out error, its entry),
    starting once the stages it reads are made, `cfg.workers` at a time on a local instance started for the
    run, or on the cluster at `ray_address`; the entries are the local backend's."""
    check_backend(backend, cfg.workers, ray_address)  # a bad backend or address fails before any output
    check_device(device, backend)
    out = Path(out)
    store = ResultsStore(cfg.results or out)
    runner = StageRunner(out)
    plan = plan_benchmark(cfg, out, store, progress, runner.log)  # a bad input fails here, before any output
    with pinned_precision(cfg.precision), pinned_device(device):  # every stage, and the workers they start
        return _run_plan(cfg, out, store, runner, plan, command, backend, ray_address, progress, device)


def check_device(device: str | None, backend: str = "local") -> None:
    """A training device the run can use: "cpu", "cuda" (here, or a Ray cluster's GPUs), or None; else ValueError."""
    if device is not None and device not in TRAINING_DEVICES:
        raise ValueError(f"device {device!r}: expected one of {TRAINING_DEVICES} (or none: CUDA where torch sees one)")
    if device == "cuda" and backend == "local":
        import torch

        if not torch.cuda.is_available():
            raise ValueError("device 'cuda': torch sees no CUDA device on this machine (with the ray backend, the "
                             "cluster's GPUs are asked for)")  # fmt: skip


def _run_plan(
    cfg: BenchmarkConfig,
    out: Path,
    store: ResultsStore,
    runner: StageRunner,
    plan: Plan,
    command: str,
    backend: str = "local",
    ray_address: str | None = None,
    progress: bool = True,
    device: str | None = None,
) -> dict:
    from tqdm.auto import tqdm

    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / "benchmark.json", cfg.to_dict())
    graph = Graph(runner, claims=store.root)
    if backend == "local":  # with Ray they are tasks of the stage graph (below)
        for step in plan.evaluations.values():
            graph.ensure(step)
    planned = {(b.method.name, b.seed): b.evaluation.fp for b in plan.runs}
    notes = []
    for field_name, path in given_fields(cfg).items():
        notes.append(
            f"{given_stage(field_name)} was not trained in this run: it is `{path}` ({field_name}). "
            "Its held-out evaluation is not run here: which videos it was trained on is not known to "
            "this run."
        )

    def report() -> dict:  # rewritten after every entry: a run cut short still has a report
        return write_results(
            cfg,
            out,
            runner,
            plan.methods,
            command,
            store,
            planned,
            plan.protocol,
            notes,
            upstream={name: step.fp for name, step in plan.upstream.items()},
        )

    results: dict = {}
    # with Ray, the entries the results folder holds are restored here; the others become tasks
    missing = []
    if backend != "local":
        missing = [b for b in plan.runs if store.matching(b.method.name, b.seed, b.evaluation.fp) is None]
    as_tasks = {(b.method.name, b.seed) for b in missing}
    for b in plan.runs:
        if (b.method.name, b.seed) not in as_tasks:
            _make_entry(plan, runner, graph, b.method.name, b.seed, command)
            results = report()
    if backend == "local":
        return results
    if not missing:  # every entry stored: the held-out evaluations are restored (or made) here, without Ray
        for step in plan.evaluations.values():
            graph.ensure(step)
        return report()
    graph.ensure(plan.data)  # here: collection and annotation spread over their own workers
    stages = _stage_tasks(plan, runner, missing)
    index = {step.name: i for i, step in enumerate(stages)}
    gpu = {"num_gpus": 1} if device == "cuda" else {}
    jobs, after, resources, names = [], [], [], []
    for step in stages:  # each upstream stage (or its held-out evaluation) once the stages it reads are made
        jobs.append((make_stage_task, (cfg.to_dict(), str(out), step.name)))
        after.append([index[u.name] for u in step.upstream if u.name in index])
        trains = step.name in plan.upstream and step.claim  # not a given stage, nor a held-out evaluation
        resources.append(gpu if trains else {})
        names.append(step.name)
    for b in missing:  # each (method, seed) branch once its upstream stages are made
        jobs.append((make_entry_task, (cfg.to_dict(), str(out), command, b.method.name, b.seed)))
        after.append([index[u.name] for u in _closure(b.train.upstream) if u.name in index])
        resources.append(gpu)
        names.append(f"seed{b.seed}/{b.method.name}")
    done = map_graph(
        run_task, jobs, after, workers=cfg.workers, ray_address=ray_address, resources=resources, names=names
    )
    for _, made in tqdm(done, total=len(jobs), desc="stages", unit="stage", disable=not progress):
        runner.log(f"[{made}] made by a Ray task")
        results = report()
    return results


def _closure(steps: list[Step]) -> list[Step]:
    """`steps` and everything upstream of them, each once, upstream first."""
    seen: dict[str, Step] = {}

    def visit(step: Step) -> None:
        if step.name not in seen:
            for upstream in step.upstream:
                visit(upstream)
            seen[step.name] = step

    for step in steps:
        visit(step)
    return list(seen.values())


def _stage_tasks(plan: Plan, runner: StageRunner, missing: list[Branch]) -> list[Step]:
    """The stages the Ray backend runs as tasks: the upstream stages the missing branches read and every
    declared held-out evaluation, with what they build on, less the data step and what is already made."""
    wanted = [u for b in missing for u in b.train.upstream] + list(plan.evaluations.values())
    return [s for s in _closure(wanted) if s.name != plan.data.name and not runner.is_done(s.name, s.fp)]


def run_task(fn: Callable[..., str], args: tuple) -> str:
    """A task of the stage graph (`map_graph` pickles functions by name: these are module-level)."""
    return fn(*args)


def make_stage_task(cfg_dict: dict[str, Any], out: str, name: str) -> str:
    """One upstream stage (or held-out evaluation) in a worker process (a Ray task): the plan made again from
    the configuration, then the stage made as the local backend makes it (its upstream are done)."""
    cfg = dataclasses.replace(dataclass_from_dict(BenchmarkConfig, cfg_dict, check_types=False), workers=1)
    store, runner = ResultsStore(cfg.results or out), StageRunner(out, log=lambda message: None)
    plan = plan_benchmark(cfg, Path(out), store, progress=False, log=runner.log)
    steps = {s.name: s for s in _closure([b.train for b in plan.runs] + list(plan.evaluations.values()))}
    with pinned_precision(cfg.precision):
        Graph(runner, claims=store.root).ensure(steps[name])
    return name


def _make_entry(plan: Plan, runner: StageRunner, graph: Graph, method: str, seed: int, command: str) -> None:
    """Train, evaluate and measure (method, seed) unless done or stored, and store its entry: under one claim on
    the results folder, so that another run sharing it waits, then restores it."""
    branch = plan.branch(method, seed)
    with claim(plan.context.store.root, f"entry-seed{seed}-{method}-{branch.evaluation.fp}", runner.log):
        graph.ensure(branch.evaluation)
        graph.ensure(branch.offline)
        _store_entry(plan.context, branch, plan.protocol, command)


def make_entry_task(cfg_dict: dict[str, Any], out: str, command: str, method: str, seed: int) -> str:
    """One (method, seed) branch in a worker process (a Ray task): the plan made again from the configuration
    (deterministic: the same stages and fingerprints), then `_make_entry`. Its evaluation runs in this process."""
    cfg = dataclasses.replace(dataclass_from_dict(BenchmarkConfig, cfg_dict, check_types=False), workers=1)
    store, runner = ResultsStore(cfg.results or out), StageRunner(out, log=lambda message: None)
    plan = plan_benchmark(cfg, Path(out), store, progress=False, log=runner.log)
    with pinned_precision(cfg.precision):
        _make_entry(plan, runner, Graph(runner, claims=store.root), method, seed, command)
    return f"seed{seed}/{method}"


def protocol_fingerprint(ctx: PlanContext) -> str:
    """What every method of one comparison shares: the data, the evaluation and the training budget.
    Entries of other methods join a report only when theirs is the same."""
    cfg = ctx.cfg
    shared = {
        "data": ctx.data.fp,
        "tasks": ctx.tasks,
        "eval_episodes": cfg.eval_episodes,
        "horizon": cfg.horizon,
        "labeled_per_task": cfg.labeled_per_task,
        "policy_preset": cfg.policy_preset,
        "policy_max_steps": cfg.policy_max_steps,
        "policy_batch_size": cfg.policy_batch_size,
        "policy_lr": cfg.policy_lr,
    }
    if cfg.policy_overrides:  # only when set: the fingerprints of runs without them stay what they were
        shared["policy_overrides"] = cfg.policy_overrides
    if cfg.converges:  # epochs and the stopping rule replace the step count
        shared.pop("policy_max_steps")
        shared["budget"] = cfg.budget_rule()
    return fingerprint("protocol", with_precision(cfg, shared), [])


def _upstream_step(ctx: PlanContext, name: str) -> Step:
    """The stage that makes upstream `name`, as its policy folder registered it (`anytraj.policies.upstream`):
    trained, or the trained checkpoint the stage's `given_by` field names."""
    if name not in registered_upstream():
        raise ValueError(f"no benchmark stage makes {name!r}; known upstream stages: {registered_upstream()}")
    spec = upstream_stage(name)
    if given_checkpoint(ctx.cfg, name):
        return _given_step(spec, Path(given_checkpoint(ctx.cfg, name)), ctx.out / name)
    return _registered_step(ctx, name)


def stage_config(cfg: BenchmarkConfig, spec: Any, tasks: list[str] | None = None) -> dict[str, Any]:
    """The config (and so the fingerprint) `cfg` gives registered upstream stage `spec`, as stored: tuples become
    lists; the video tasks only for a stage that learns from a subset (the other stages' stay as they were).
    `tasks`: the evaluated tasks, when already resolved."""
    config = json.loads(json.dumps(spec.config(stage_budget(cfg))))
    if spec.videos is not None:
        config["video_tasks"] = video_tasks(cfg, spec.videos, tasks)
    return config


def _registered_step(ctx: PlanContext, name: str) -> Step:
    """A registered upstream stage: trained once (seed 0) into out/<name>, its checkpoint (when small) and
    summary stored in the results folder's upstream/<name>/ and restored from there when the fingerprint matches."""
    spec, store = upstream_stage(name), ctx.store
    run_dir = ctx.out / name
    config = stage_config(ctx.cfg, spec, ctx.tasks)
    metrics = {"metrics.jsonl": run_dir / "metrics.jsonl", "summary.json": run_dir / "summary.json"}

    def run(resume: bool) -> None:
        summary = spec.run(UpstreamRun(ctx.dataset, run_dir, config, resume=resume, progress=ctx.progress))
        write_json_atomic(run_dir / "summary.json", {"description": spec.description, "summary": summary})
        checkpoint = spec.checkpoint(run_dir)  # chosen now that it has trained (best/ or last/)
        stored = {"checkpoint": checkpoint, **metrics}
        if (checkpoint / "model.safetensors").stat().st_size > MAX_STORED_CHECKPOINT_BYTES:
            stored.pop("checkpoint")  # too big to commit: only its fingerprint and summary are kept
        store.save_upstream(
            name,
            step.fp,
            stored,
            {
                "config": config,
                "date": date.today().isoformat(),
                "description": spec.description,
                "summary": summary,
                "checkpoint_dir": checkpoint.relative_to(run_dir).as_posix(),
            },
        )

    def restore() -> bool:
        folder = store.upstream(name, step.fp)
        if folder is None or not (folder / "checkpoint" / "model.safetensors").exists():
            return False
        # back where it was chosen from (entries stored before that was recorded: where the stage would choose now)
        chosen = json.loads((folder / "entry.json").read_text()).get("checkpoint_dir")
        store.restore_upstream(
            name, {"checkpoint": run_dir / chosen if chosen else spec.checkpoint(run_dir), **metrics}
        )
        return True

    step = Step(name, with_precision(ctx.cfg, config), [ctx.data], [run_dir], run, restore, claim=True)
    return step


def upstream_checkpoint(out: Path, stage: str) -> Path:
    """The checkpoint a policy gets from upstream stage `stage` of run folder `out`."""
    return upstream_stage(stage).checkpoint(out / stage)


def train_upstream(
    cfg: BenchmarkConfig, kind: str, out: str | Path, resume: bool = False, progress: bool = True
) -> dict[str, Any]:
    """Train upstream stage `kind` alone on `cfg.dataset` into `out`, with the config `cfg`'s benchmark would give
    it (`anytraj train-upstream`), then the held-out evaluation it declares. Returns (and writes to
    out/stage.json) {"kind", "description", "config", "checkpoint", "summary", "evaluation"} (the evaluation's
    name; its results in out/<name>.json), and the evaluation's results under "evaluation_results"."""
    from anytraj.data.splits import held_out_split
    from anytraj.data.tracks_sidecar import sidecar_path

    if kind not in registered_upstream():
        raise ValueError(f"unknown upstream stage {kind!r}; registered: {', '.join(registered_upstream())}")
    if cfg.dataset is None or not Path(cfg.dataset).is_file():
        raise FileNotFoundError(f"dataset {cfg.dataset}: no such file (expected an anytraj HDF5 dataset)")
    spec, out, dataset = upstream_stage(kind), Path(out), Path(cfg.dataset)
    if spec.reads_tracks and not sidecar_path(dataset).is_file():
        raise FileNotFoundError(
            f"{sidecar_path(dataset)}: stage {kind!r} trains on point tracks, and {dataset} has "
            f"none: run `anytraj annotate {dataset}` first"
        )
    if out.exists() and any(out.iterdir()) and not resume:
        raise FileExistsError(f"--out {out} is not empty: pass --resume to continue that run, or another --out")
    split = held_out_split(dataset)  # as the benchmark: "all" when nothing is held out (tiny datasets)
    config = stage_config(cfg, spec)
    with pinned_precision(cfg.precision):
        summary = spec.run(UpstreamRun(dataset, out, config, resume=resume, progress=progress))
        checkpoint = spec.checkpoint(out)
        evaluation = None
        if spec.evaluation is not None:
            evaluation = spec.evaluation.run(checkpoint, dataset, spec.evaluation.config(stage_budget(cfg), split))
            write_json_atomic(out / f"{spec.evaluation.name}.json", evaluation)
    record = {
        "kind": kind,
        "description": spec.description,
        "config": config,
        "checkpoint": str(checkpoint),
        "summary": summary,
        "evaluation": spec.evaluation.name if evaluation is not None else None,
    }
    write_json_atomic(out / "stage.json", record)
    return {**record, "evaluation_results": evaluation}


def _given_step(spec: Any, source: Path, run_dir: Path) -> Step:
    """The stage that copies a given trained checkpoint into the run folder (as `best/`). Its fingerprint is the
    checkpoint's content, not its path: the same weights fingerprint alike on every machine."""
    from anytraj.training.checkpoint import WEIGHTS_FILE, read_config

    weights = source / WEIGHTS_FILE
    if not weights.is_file():
        raise FileNotFoundError(
            f"{spec.given_by} {source}: expected a {spec.model_type} checkpoint folder (config.json + "
            f"{WEIGHTS_FILE}); a relative path starts at the current folder ({Path.cwd()}). "
            f"`--set {spec.given_by}=null` trains one instead"
        )
    model_type = read_config(source).get("model_type")
    if spec.model_type is not None and model_type != spec.model_type:
        raise ValueError(f"{spec.given_by} {source}: holds a {model_type!r} model, expected a {spec.model_type}")
    digest = hashlib.sha256(weights.read_bytes()).hexdigest()[:16]

    def run(resume: bool) -> None:
        target = run_dir / "best"
        if not (target / WEIGHTS_FILE).exists():
            copy_folder(source, target)

    return Step(spec.kind, {"given": digest}, [], [run_dir], run)


def _evaluation_step(ctx: PlanContext, stage: Step) -> Step:
    """The held-out evaluation a stage declares (`UpstreamStage.evaluation`) of its checkpoint, stored in the
    results folder's upstream/<evaluation name>/."""
    spec, store = upstream_stage(stage.name), ctx.store
    evaluation = spec.evaluation
    name = evaluation.name
    path = ctx.out / f"{name}.json"
    config = evaluation.config(stage_budget(ctx.cfg), ctx.split)

    def run(resume: bool) -> None:
        write_json_atomic(path, evaluation.run(spec.checkpoint(ctx.out / stage.name), ctx.dataset, config))
        store.save_upstream(name, step.fp, {path.name: path}, {"date": date.today().isoformat()})

    def restore() -> bool:
        if store.upstream(name, step.fp) is None:
            return False
        store.restore_upstream(name, {path.name: path})
        return True

    step = Step(name, config, [stage], [path], run, restore, claim=True)
    return step


def _policy_step(ctx: PlanContext, upstream: dict[str, Step], method: Method, seed: int) -> Step:
    from anytraj.policies import policy_config, policy_spec, policy_train_config, train_policy

    cfg, out, split = ctx.cfg, ctx.out, ctx.split
    run_dir = out / "policies" / f"seed{seed}" / method.name
    length = {"epochs": cfg.policy_epochs} if cfg.converges else {"max_steps": cfg.policy_max_steps}
    recipe = policy_spec(method.policy).training  # the method's own optimizer (e.g. DP's), over the shared lr
    train_cfg = policy_train_config(
        run_dir,
        method.policy,
        **length,
        batch_size=cfg.policy_batch_size,
        lr=None if "lr" in recipe else cfg.policy_lr,
        seed=seed,
        progress=ctx.progress,
        **early_stop_fields(cfg),
    )
    valid_split = split if cfg.converges else None  # the held-out episodes the checkpoint is chosen on
    overrides = {**cfg.policy_overrides, **dict(method.overrides)}
    sources = method.upstream_stages(cfg.policy_preset, cfg.policy_overrides)  # kind -> stage
    labeled = method.labeled_per_task or cfg.labeled_per_task

    def run(resume: bool) -> None:
        resume = resume and (run_dir / "resume" / "training_state.pt").exists()
        checkpoints = {kind: upstream_checkpoint(out, stage) for kind, stage in sources.items()}
        train_policy(
            method.policy,
            ctx.dataset,
            train_cfg,
            upstream=checkpoints,
            preset=cfg.policy_preset,
            labeled_per_task=labeled,
            overrides=overrides,
            resume=resume,
            valid_split=valid_split,
        )

    # the resolved model config: a changed preset default re-runs the stage like a changed flag
    model = policy_config(method.policy, cfg.policy_preset, **overrides)
    config = {
        "method": method.name,
        "policy": method.policy,
        "model": model.to_dict(),
        "overrides": overrides,
        "labeled_per_task": labeled,
        "upstream": sources,
        "preset": cfg.policy_preset,
        "max_steps": cfg.policy_max_steps,
        "batch_size": cfg.policy_batch_size,
        "lr": cfg.policy_lr,
        "seed": seed,
    }
    if recipe:  # only where a method has one: the other methods' fingerprints stay what they were
        config["recipe"] = recipe
    if cfg.converges:
        config |= {"max_steps": None, "budget": cfg.budget_rule(), "valid_split": split}
    steps = [ctx.data] + [upstream[stage] for stage in sources.values()]
    return Step(f"seed{seed}/{method.name}/train", with_precision(cfg, config), steps, [run_dir], run)


def policy_checkpoint(cfg: BenchmarkConfig, out: Path, method: str, seed: int) -> Path:
    """The checkpoint of (method, seed) that is evaluated: the one chosen on held-out data under the
    "converge" budget, the last one under "steps"."""
    return out / "policies" / f"seed{seed}" / method / ("best" if cfg.converges else "last")


def _eval_step(ctx: PlanContext, method: Method, seed: int, train: Step) -> Step:
    from anytraj.evaluation.rollout import EvalConfig

    cfg, out, store = ctx.cfg, ctx.out, ctx.store
    path = out / "evals" / f"seed{seed}" / f"{method.name}.json"
    videos = path.with_name(f"{method.name}_videos")
    eval_cfg = EvalConfig(
        tasks=ctx.tasks,
        episodes=cfg.eval_episodes,
        seed=seed,
        horizon=cfg.horizon,
        videos=cfg.videos if seed == 0 else 0,
    )

    def run(resume: bool) -> None:
        from anytraj.evaluation.rollout import evaluate, format_results, write_results

        checkpoint = policy_checkpoint(cfg, out, method.name, seed)
        result = evaluate(checkpoint, eval_cfg, workers=cfg.workers, video_dir=videos, progress=ctx.progress)
        ctx.log(f"{method.name}, seed {seed}:\n{format_results(result)}")
        write_results(result, path)

    def restore() -> bool:
        if store.matching(method.name, seed, step.fp) is None:
            return False
        store.restore_eval(method.name, seed, path, videos)
        return True

    step = Step(f"seed{seed}/{method.name}/eval", dataclasses.asdict(eval_cfg), [train], [path, videos], run, restore)
    return step


def _offline_step(ctx: PlanContext, method: Method, seed: int, train: Step) -> Step:
    """Held-out action error against the expert (and, for ATM, with the tracks held still)."""
    cfg, out, store, split = ctx.cfg, ctx.out, ctx.store, ctx.split
    path = out / "evals" / f"seed{seed}" / f"{method.name}.offline.json"

    def run(resume: bool) -> None:
        from anytraj.evaluation.policy_offline import offline_action_errors

        checkpoint = policy_checkpoint(cfg, out, method.name, seed)
        write_json_atomic(path, {"split": split, "errors": offline_action_errors(checkpoint, ctx.dataset, split)})

    def restore() -> bool:
        entry = store.entry(method.name, seed)
        if entry is None or entry.get("offline_fingerprint") != step.fp:
            return False
        store.restore_offline(method.name, seed, path)
        return True

    step = Step(f"seed{seed}/{method.name}/offline", {"split": split}, [train], [path], run, restore)
    return step


def _store_entry(ctx: PlanContext, branch: Branch, protocol: str, command: str) -> None:
    """Write (method, seed) to the results folder unless it already holds exactly this entry."""
    method, seed = branch.method, branch.seed
    entry = ctx.store.matching(method.name, seed, branch.evaluation.fp)
    if entry is not None and entry.get("offline_fingerprint") == branch.offline.fp:
        return
    info = _store_info(branch, protocol, command)
    evals = ctx.out / "evals" / f"seed{seed}"
    policy_dir = policy_checkpoint(ctx.cfg, ctx.out, method.name, seed)
    metrics = policy_dir.parent / "metrics.jsonl"
    if metrics.exists():
        info["training"] = training_summary(metrics)
    ctx.store.save_entry(
        method.name,
        seed,
        info,
        evals / f"{method.name}.json",
        evals / f"{method.name}.offline.json",
        evals / f"{method.name}_videos",
        policy_dir if policy_dir.exists() else None,
        metrics if metrics.exists() else None,
    )


def _store_info(branch: Branch, protocol: str, command: str) -> dict[str, Any]:
    """entry.json of a (method, seed): its fingerprints, stage configs and provenance."""
    method, train, evaluation, offline = branch.method, branch.train, branch.evaluation, branch.offline
    return {
        "policy": method.policy,
        "description": method.description,
        "overrides": dict(method.overrides),
        "eval_fingerprint": evaluation.fp,
        "offline_fingerprint": offline.fp,
        "train_fingerprint": train.fp,
        "protocol_fingerprint": protocol,
        "train_config": train.config,
        "eval_config": evaluation.config,
        "date": date.today().isoformat(),
        "command": command,
        "versions": software_versions(),
    }
