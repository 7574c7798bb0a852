"""The paper's experiment as one command (`anytraj benchmark`).

collect (expert episodes: `labeled_per_task` with actions, the rest action-free) -> annotate
(sim tracks) -> the upstream stages the methods need (the track transformer, trained on every
episode's video, and its held-out track error) -> per method and seed: train the policy on the
labeled episodes, evaluate it in closed loop, and its held-out action error -> results.json +
report.md + report.html. Methods are data (benchmark/methods.py): any registered policy is one.
Ablations add variants (and, for image masking, a second track transformer) that reuse every
cached stage they share with the main methods.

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
import os
import platform
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import date
from importlib import metadata
from pathlib import Path
from typing import Any

from anytraj.atomic import copy_folder, write_json_atomic
from anytraj.benchmark.claims import claim
from anytraj.benchmark.health import assemble_health
from anytraj.benchmark.methods import Method, method_by_name, methods_for
from anytraj.benchmark.stages import FINGERPRINT_SCHEMA, StageRunner, fingerprint
from anytraj.benchmark.store import MAX_STORED_CHECKPOINT_BYTES, ResultsStore, without_superseded
from anytraj.config_io import dataclass_from_dict
from anytraj.envs.factory import DEFAULT_ENV
from anytraj.policies.ablations import experiment_methods, registered_ablations
from anytraj.policies.upstream import ConvergeRule, StageBudget, UpstreamRun, registered_upstream, upstream_stage
from anytraj.training.precision import FIXED_PRECISIONS, pinned_precision
from anytraj.workers import check_backend, map_unordered


@dataclass
class BenchmarkConfig:
    """Every knob of the benchmark; `to_dict()` goes into results.json."""

    # -- methods (registered policy names; see benchmark/methods.py) --
    methods: list[str] = field(default_factory=lambda: list(experiment_methods("comparison").methods))
    # A results folder meant to be committed (e.g. docs/results/mw10): finished entries are stored
    # and reused there. None: the run folder.
    results: str | None = None

    # -- tasks and data --
    # The simulator (a registered env name, see `anytraj.envs.available_envs()`).
    env: str = DEFAULT_ENV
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
    # Tracker parameters over BENCHMARK_TRACKER_PARAMS, e.g. {"geometry": "ray"}: the exact sim tracks
    # (a new annotation, so every method runs again).
    tracker_params: dict[str, Any] = field(default_factory=dict)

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
    # A trained track transformer (checkpoint folder) used instead of training one, e.g. the committed
    # docs/results/mw10/upstream/track_transformer/checkpoint. Its training videos are unknown here, so
    # the held-out track evaluation is skipped; the ablations' own track transformers are still trained.
    tracks_checkpoint: str | None = None

    # -- policies (ATM, BC and the ablation variants; one run per seed) --
    policy_preset: str = "small"
    # Policy config fields for every method (a method's own overrides win), e.g. {"frame_history": 2}.
    policy_overrides: dict[str, Any] = field(default_factory=dict)
    # Policy config fields for one method each, after its own, e.g. {"vpt": {"pseudo_ratio": 1.0}} (part of that
    # method's fingerprints, not of the protocol).
    method_overrides: dict[str, dict[str, Any]] = field(default_factory=dict)
    # 600 x 32 = ~2 passes over mw10's 100 labeled episodes: ~6 min per policy here (49 samples/s);
    # with two policies per seed and 15 min per 200-episode evaluation, a seed costs ~45 min.
    policy_max_steps: int = 600
    policy_batch_size: int = 32
    policy_lr: float = 5e-4

    # -- the training budget rule, one for every method --
    # "steps": each policy trains policy_max_steps and its last checkpoint is evaluated (the protocol of the
    # committed results). "converge": each policy trains up to policy_epochs passes over its own training
    # data, validated after every epoch by its action error on the held-out split, stopped once
    # early_stop_patience validations in a row have not lowered that error by early_stop_min_delta
    # (relative), and its best checkpoint is evaluated; the track transformer is stopped by the same rule
    # on its validation loss (tracks_epochs is its cap). Epochs, not steps: a method with more training
    # data (VPT's pseudo-labels) or a slower-converging objective (Diffusion Policy) gets what it needs.
    budget: str = "steps"
    policy_epochs: int = 100
    early_stop_patience: int = 5
    early_stop_min_delta: float = 0.01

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

    # -- numerics: part of the protocol --
    # Training and closed-loop inference of every stage, "fp32" or "bf16" (autocast; a CPU without native
    # bf16 emulates it, ~10x slower). Pinned rather than chosen per machine ("auto", the interactive default),
    # so that every CPU kind extends a results folder with the same numerics; bf16 is another protocol.
    precision: str = "fp32"

    # Worker processes for collection, annotation and evaluation.
    workers: int = 2

    def __post_init__(self) -> None:
        if not self.methods:
            raise ValueError("BenchmarkConfig.methods is empty: name at least one method (e.g. atm,bc)")
        for name in self.methods:
            method_by_name(name)  # an unknown name fails here, before anything is written
        unknown = sorted(set(self.ablations) - set(registered_ablations()))
        if unknown:
            raise ValueError(f"unknown ablation(s) {unknown}; expected some of {registered_ablations()}")
        for name in ("episodes_per_task", "seeds", "eval_episodes", "horizon", "policy_max_steps", "workers"):
            if getattr(self, name) <= 0:
                raise ValueError(f"BenchmarkConfig.{name} must be > 0, got {getattr(self, name)}")
        if not 0 < self.labeled_per_task <= self.episodes_per_task:
            raise ValueError(
                f"labeled_per_task must be in 1..episodes_per_task ({self.episodes_per_task}), got {self.labeled_per_task}"
            )
        if self.budget not in BUDGETS:
            raise ValueError(f"BenchmarkConfig.budget must be one of {BUDGETS}, got {self.budget!r}")
        for name in ("policy_epochs", "early_stop_patience"):
            if getattr(self, name) <= 0:
                raise ValueError(f"BenchmarkConfig.{name} must be > 0, got {getattr(self, name)}")
        if not 0.0 <= self.early_stop_min_delta < 1.0:
            raise ValueError(f"BenchmarkConfig.early_stop_min_delta must be in [0, 1), got {self.early_stop_min_delta}")
        if self.precision not in FIXED_PRECISIONS:
            raise ValueError(f"BenchmarkConfig.precision must be one of {FIXED_PRECISIONS}, got {self.precision!r}")
        if not isinstance(self.method_overrides, dict) or not all(
            isinstance(v, dict) for v in self.method_overrides.values()
        ):
            raise ValueError(f"BenchmarkConfig.method_overrides must map method names to dicts of policy config "
                             f"fields, got {self.method_overrides!r}")  # fmt: skip
        if not isinstance(self.tracker_params, dict):
            raise ValueError(f"BenchmarkConfig.tracker_params must be a dict, got {self.tracker_params!r}")
        from anytraj.tracking.annotate import check_tracker

        check_tracker(self.tracker, benchmark_tracker_params(self)[0])  # a bad name or value fails here

    @property
    def converges(self) -> bool:
        """Whether stages train by the "converge" budget rule (held-out selection, early stopping)."""
        return self.budget == "converge"

    def budget_rule(self) -> dict[str, Any]:
        """The rule as fingerprints record it (only under "converge": "steps" fingerprints stay what they were)."""
        return {"budget": self.budget, "policy_epochs": self.policy_epochs, "tracks_epochs": self.tracks_epochs,
                "early_stop_patience": self.early_stop_patience,
                "early_stop_min_delta": self.early_stop_min_delta}  # fmt: skip

    def task_list(self) -> list[str]:
        from anytraj.envs import resolve_tasks
        from anytraj.envs.factory import check_installed

        check_installed(self.env)  # e.g. LIBERO without its assets: one line, before anything is written
        return resolve_tasks(self.suite, self.tasks, env_name=self.env)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


BUDGETS = ("steps", "converge")

# The tracker parameters every committed benchmark result was annotated with: the sim tracker's "pixel"
# geometry, from before its exact ray casts (tracking/sim.py). Kept so that the committed results stay
# reproducible and extendable; moving the benchmark to "ray" means running every method again.
BENCHMARK_TRACKER_PARAMS: dict[str, dict[str, Any]] = {"sim": {"geometry": "pixel"}}


def benchmark_tracker_params(cfg: BenchmarkConfig) -> tuple[dict[str, Any], dict[str, Any]]:
    """(the parameters the benchmark's tracker runs with, those its fingerprint records: only the ones
    that differ from BENCHMARK_TRACKER_PARAMS, so that fingerprints made before it stay valid)."""
    base = BENCHMARK_TRACKER_PARAMS.get(cfg.tracker, {})
    changed = {k: v for k, v in cfg.tracker_params.items() if k not in base or base[k] != v}
    return {**base, **cfg.tracker_params}, changed


# Scales. "cpu" (the defaults) is what fits this 2-core machine for mw10; "demo" is `make demo`'s
# ATM vs BC on four tasks in ~10 minutes (docs/getting-started.md: "What the demo shows"); "tiny" is the end-to-end
# test (seconds per stage, numbers meaningless); "paper" is the paper's training lengths, for a GPU.
PRESETS: dict[str, dict[str, Any]] = {
    "cpu": {},
    "demo": {
        # the four mw10 tasks on which the committed ATM and BC results differ most (docs/results/mw10)
        "tasks": "door-open,window-open,window-close,drawer-close",
        "episodes_per_task": 12,  # 10 labeled + 2 action-free per task, the last one held out
        # the track transformer pre-trained on mw10's action-free videos (70 min here), not retrained
        "tracks_checkpoint": "docs/results/mw10/upstream/track_transformer/checkpoint",
        # 2 frames of history instead of 5: a training sample costs ~linearly in frames
        "policy_overrides": {"frame_history": 2},
        "policy_max_steps": 250,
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
    """A scale preset with `overrides` applied, e.g. `benchmark_config("demo", seeds=2)`, resolved as the command
    line resolves it: a given dataset names its simulator (unless `env` is given), and a suite's customary episode
    budget (LIBERO's libero_goal: 300) is the horizon unless `horizon` or the preset sets one."""
    if preset not in PRESETS:
        raise ValueError(f"unknown benchmark preset {preset!r}; presets: {sorted(PRESETS)}")
    fields = {**PRESETS[preset], **overrides}
    if overrides.get("dataset") and "env" not in overrides and Path(overrides["dataset"]).is_file():
        from anytraj.data.format import Dataset
        from anytraj.envs import env_name_of

        with Dataset(
            overrides["dataset"]
        ) as ds:  # e.g. import-libero's files name "libero" (a missing one: the run says so)
            fields["env"] = env_name_of(ds.env_args)
    if "horizon" not in fields and overrides.get("suite"):
        from anytraj.envs import env_spec

        budget = (env_spec(fields.get("env", DEFAULT_ENV)).suite_horizons or {}).get(overrides["suite"])
        if budget is not None:
            fields["horizon"] = budget
    return dataclass_from_dict(BenchmarkConfig, fields)


# ---------------------------------------------------------------------------------------------
# The stage graph


@dataclass
class Step:
    """One stage of the graph: what `StageRunner.run` needs, the steps it builds on, and how to
    restore its outputs from a results folder instead of computing them."""

    name: str
    config: dict[str, Any]
    upstream: list[Step]
    outputs: list[Path]
    fn: Callable[[bool], None]
    restore: Callable[[], bool] | None = None  # copies stored outputs in; True when it did
    # Made under a claim on the results folder (benchmark/claims.py): a stage that stores what it makes there,
    # so that two runs sharing the folder make it once.
    claim: bool = False
    fp: str = ""

    def __post_init__(self) -> None:
        self.fp = fingerprint(self.name, self.config, [u.fp for u in self.upstream])


class Graph:
    """Runs steps on demand: a step whose record is current is skipped without touching its
    upstream; one that a results folder holds is restored; anything else runs after its upstream."""

    def __init__(self, runner: StageRunner, claims: Path | None = None) -> None:
        self.runner = runner
        self.claims = claims  # the results folder whose claims `claim` steps are made under
        self._seen: set[str] = set()

    def ensure(self, step: Step) -> None:
        if step.name in self._seen:
            return
        done = self.runner.is_done(step.name, step.fp)
        if not done and step.claim and self.claims is not None:
            with claim(self.claims, f"{step.name}-{step.fp}", self.runner.log):  # another run may be making it
                self._make(step, done)
        else:
            self._make(step, done)
        self._seen.add(step.name)

    def _make(self, step: Step, done: bool) -> None:
        if not done and step.restore is not None and step.restore():
            self.runner.record_restored(step.name, step.config, step.fp)
            return
        if not done:
            for upstream in step.upstream:
                self.ensure(upstream)
        self.runner.run(step.name, step.config, step.outputs, step.fn, [u.fp for u in step.upstream])


def _noop(resume: bool) -> None:
    pass


@dataclass
class Plan:
    """Every step of a benchmark, with its fingerprint, before anything runs."""

    methods: list[Method]
    dataset: Path
    data: Step
    split: str
    upstream: dict[str, Step]  # stage name -> step
    evaluations: dict[str, Step]  # name -> the held-out evaluation a trained upstream stage declares
    runs: list[tuple[Method, int, Step, Step, Step]]  # (method, seed, train, eval, offline) in run order
    protocol: str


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
    trained_on_tracks = [s for s in stages if upstream_stage(s).reads_tracks and not _given_checkpoint(cfg, s)]
    with_tracks = not _given_fields(cfg) or bool(trained_on_tracks)
    dataset, data, split = _data_steps(cfg, out, tasks, progress, with_tracks=with_tracks)
    if cfg.converges and split == "all":
        raise ValueError(f"budget 'converge' chooses checkpoints on held-out episodes, and {dataset} has no "
                         "'valid' split: collect at least 2 action-free episodes per task (episodes_per_task - "
                         "labeled_per_task >= 2), or give a dataset with mask/valid")  # fmt: skip
    upstream: dict[str, Step] = {}
    for stage in stages:
        upstream[stage] = _upstream_step(cfg, out, store, dataset, data, stage, progress)
    evaluations = {}  # the held-out evaluations the trained stages declare (the track transformer's track error)
    for stage, step in upstream.items():
        if upstream_stage(stage).evaluation is not None and not _given_checkpoint(cfg, stage):
            evaluation = _evaluation_step(cfg, out, store, dataset, step, split)
            evaluations[evaluation.name] = evaluation
    # The main methods over every seed first (a cut-short run still answers the main question), then the ablations
    main = len(cfg.methods)
    order = [(m, s) for m in methods for s in range(cfg.seeds)]
    order.sort(key=lambda ms: (methods.index(ms[0]) >= main, ms[1], methods.index(ms[0])))
    runs = []
    for method, seed in order:
        train = _policy_step(cfg, out, dataset, data, upstream, method, seed, split, progress)
        evaluation = _eval_step(cfg, out, store, method, seed, tasks, train, progress, log)
        offline = _offline_step(cfg, out, store, dataset, method, seed, train, split)
        runs.append((method, seed, train, evaluation, offline))
    return Plan(methods, dataset, data, split, upstream, evaluations, runs, protocol_fingerprint(cfg, data))


def run_benchmark(
    cfg: BenchmarkConfig,
    out: str | Path,
    command: str = "",
    progress: bool = True,
    backend: str = "local",
    ray_address: str | None = None,
) -> dict:
    """Run (or resume) what the methods need; returns the results dict also written to results.json.

    backend "ray": the shared stages (data, upstream stages) run here, then every (method, seed) branch as one
    Ray task (training, evaluation, held-out error, its entry), `cfg.workers` at a time on a local instance
    started for the run, or on the cluster at `ray_address`; the entries are the local backend's."""
    check_backend(backend, cfg.workers, ray_address)  # a bad backend or address fails before any output
    out = Path(out)
    store = ResultsStore(cfg.results or out)
    runner = StageRunner(out)
    plan = plan_benchmark(cfg, out, store, progress, runner.log)  # a bad input fails here, before any output
    with pinned_precision(cfg.precision):  # every stage, and the workers they start
        return _run_plan(cfg, out, store, runner, plan, command, backend, ray_address, progress)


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
) -> dict:
    from tqdm.auto import tqdm

    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / "benchmark.json", cfg.to_dict())
    graph = Graph(runner, claims=store.root)
    for step in plan.evaluations.values():
        graph.ensure(step)
    planned = {(m.name, seed): evaluation.fp for m, seed, _, evaluation, _ in plan.runs}
    notes = []
    for field_name, path in _given_fields(cfg).items():
        notes.append(f"{_given_stage(field_name)} was not trained in this run: it is `{path}` ({field_name}). "
                     "Its held-out evaluation is not run here: which videos it was trained on is not known to "
                     "this run.")  # fmt: skip

    def report() -> dict:  # rewritten after every entry: a run cut short still has a report
        return write_results(cfg, out, runner, plan.methods, command, store, planned, plan.protocol, notes,
                             upstream={name: step.fp for name, step in plan.upstream.items()})  # fmt: skip

    results: dict = {}
    # with Ray, the entries the results folder holds are restored here; the others become tasks
    missing = [] if backend == "local" else [r for r in plan.runs if store.matching(r[0].name, r[1], r[3].fp) is None]
    as_tasks = {(method.name, seed) for method, seed, *_ in missing}
    for method, seed, *_ in plan.runs:
        if (method.name, seed) not in as_tasks:
            _make_entry(cfg, out, store, runner, graph, plan, method.name, seed, command)
            results = report()
    if not missing:
        return results
    # every branch needs the data and its upstream stages: made here first, then the branches are independent
    for _, _, train, *_ in missing:
        for step in train.upstream:
            graph.ensure(step)
    jobs = [(cfg.to_dict(), str(out), command, method.name, seed) for method, seed, *_ in missing]
    branches = map_unordered(make_entry_task, jobs, workers=cfg.workers, backend=backend, ray_address=ray_address)
    for method, seed in tqdm(branches, total=len(jobs), desc="entries", unit="entry", disable=not progress):
        runner.log(f"[seed{seed}/{method}] entry made by a {backend} task")
        results = report()
    return results


def _make_entry(cfg: BenchmarkConfig, out: Path, store: ResultsStore, runner: StageRunner, graph: Graph, plan: Plan,
                method_name: str, seed: int, command: str) -> None:  # fmt: skip
    """Train, evaluate and measure (method, seed) unless done or stored, and store its entry: under one claim on
    the results folder, so that another run sharing it waits, then restores it."""
    method, _, train, evaluation, offline = next(r for r in plan.runs if r[0].name == method_name and r[1] == seed)
    with claim(store.root, f"entry-seed{seed}-{method.name}-{evaluation.fp}", runner.log):
        graph.ensure(evaluation)
        graph.ensure(offline)
        _store_entry(cfg, out, store, method, seed, train, evaluation, offline, plan.data, command)


def make_entry_task(cfg_dict: dict[str, Any], out: str, command: str, method: str, seed: int) -> tuple[str, int]:
    """One (method, seed) branch in a worker process (a Ray task): the plan made again from the configuration
    (deterministic: the same stages and fingerprints), then `_make_entry`. Its evaluation runs in this process."""
    cfg = dataclasses.replace(dataclass_from_dict(BenchmarkConfig, cfg_dict, check_types=False), workers=1)
    store, runner = ResultsStore(cfg.results or out), StageRunner(out, log=lambda message: None)
    plan = plan_benchmark(cfg, Path(out), store, progress=False, log=runner.log)
    with pinned_precision(cfg.precision):
        _make_entry(cfg, Path(out), store, runner, Graph(runner, claims=store.root), plan, method, seed, command)
    return method, seed


def protocol_fingerprint(cfg: BenchmarkConfig, data: Step) -> str:
    """What every method of one comparison shares: the data, the evaluation and the training budget.
    Entries of other methods join a report only when theirs is the same."""
    shared = {"data": data.fp, "tasks": cfg.task_list(), "eval_episodes": cfg.eval_episodes, "horizon": cfg.horizon,
              "labeled_per_task": cfg.labeled_per_task, "policy_preset": cfg.policy_preset,
              "policy_max_steps": cfg.policy_max_steps, "policy_batch_size": cfg.policy_batch_size,
              "policy_lr": cfg.policy_lr}  # fmt: skip
    if cfg.policy_overrides:  # only when set: the fingerprints of runs without them stay what they were
        shared["policy_overrides"] = cfg.policy_overrides
    if cfg.converges:  # epochs and the stopping rule replace the step count
        shared.pop("policy_max_steps")
        shared["budget"] = cfg.budget_rule()
    return fingerprint("protocol", _with_precision(cfg, shared), [])


def _with_precision(cfg: BenchmarkConfig, config: dict[str, Any]) -> dict[str, Any]:
    """`config` with the protocol's precision when it is not fp32. Every entry committed before precision was
    pinned ran fp32 (their recorded `inference_precision`), so their fingerprints stay valid; a stage that
    trains or infers records it, and what builds on it inherits the change through its fingerprint."""
    return config if cfg.precision == "fp32" else {**config, "precision": cfg.precision}


def _data_steps(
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
            data = Step("collect", recorded, [], [], _noop)
        elif composed is not None:  # merged from collected datasets: fingerprinted by their configs
            data = Step("compose", composed, [], [], _noop)
        else:
            stat = dataset.stat()
            data = Step("dataset", {"dataset": str(dataset), "bytes": stat.st_size, "mtime": stat.st_mtime}, [], [],
                        _noop)  # fmt: skip
        from anytraj.data.splits import held_out_split

        split = held_out_split(dataset)
    else:
        dataset = out / "data" / f"{'tasks' if cfg.tasks else cfg.suite}.h5"
        collect_cfg = CollectConfig(tasks=tasks, episodes_per_task=cfg.episodes_per_task,
                                    labeled_per_task=cfg.labeled_per_task, image_size=cfg.image_size,
                                    seed=cfg.collect_seed, env_name=cfg.env)  # fmt: skip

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
            return dataset, Step("annotate", annotate_config, [data], [], _noop), split
        stat = sidecar.stat()  # other tracks brought along: taken as they are
        given = {"tracks": str(sidecar), "bytes": stat.st_size, "mtime": stat.st_mtime}
        return dataset, Step("tracks", given, [data], [], _noop), split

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
        cfg = AnnotateConfig(tracker=tracker, tracker_params=recorded_params, views=views, seed=int(attrs["seed"]),
                             sampling=dataclass_from_dict(SamplingConfig, json.loads(attrs["sampling"])))  # fmt: skip
    except (OSError, KeyError, ValueError, TypeError):
        return None
    return json.loads(json.dumps(dataclasses.asdict(cfg)))


def video_tasks(cfg: BenchmarkConfig, subset: str) -> list[str]:
    """The tasks whose videos a stage of `UpstreamStage.videos` `subset` trains on: the evaluated ones, or the
    given dataset's others."""
    from anytraj.data.format import Dataset

    evaluated = cfg.task_list()
    if subset == "evaluated":
        return evaluated
    if cfg.dataset is None:
        raise ValueError("a stage on other tasks' videos (the videos ablation) needs --dataset: a dataset holding "
                         "videos of tasks besides the evaluated ones (e.g. `anytraj cross-embodiment` makes one)")  # fmt: skip
    with Dataset(cfg.dataset) as ds:
        others = sorted({str(ds.attrs(d)["task"]) for d in ds.demo_names} - set(evaluated))
    if not others:
        raise ValueError(f"{cfg.dataset}: holds no tasks besides the evaluated {evaluated}: the videos ablation has "
                         "no other videos to train on")  # fmt: skip
    return others


def _upstream_step(
    cfg: BenchmarkConfig, out: Path, store: ResultsStore, dataset: Path, data: Step, name: str, progress: bool
) -> Step:
    """The stage that makes upstream `name`, as its policy folder registered it (`anytraj.policies.upstream`):
    trained, or the trained checkpoint the stage's `given_by` field names."""
    if name not in registered_upstream():
        raise ValueError(f"no benchmark stage makes {name!r}; known upstream stages: {registered_upstream()}")
    spec = upstream_stage(name)
    if _given_checkpoint(cfg, name):
        return _given_step(spec, Path(_given_checkpoint(cfg, name)), out / name)
    return _registered_step(cfg, out, store, dataset, data, name, progress)


def stage_budget(cfg: BenchmarkConfig) -> StageBudget:
    """What this benchmark's scale gives a registered upstream stage (its config derives its length from it)."""
    rule = None
    if cfg.converges:
        rule = ConvergeRule(policy_epochs=cfg.policy_epochs, patience=cfg.early_stop_patience,
                            min_delta=cfg.early_stop_min_delta)  # fmt: skip
    return StageBudget(labeled_per_task=cfg.labeled_per_task, policy_steps=cfg.policy_max_steps,
                       policy_batch_size=cfg.policy_batch_size, policy_lr=cfg.policy_lr,
                       pretrain_steps=cfg.tracks_max_steps, pretrain_epochs=cfg.tracks_epochs,
                       pretrain_batch_size=cfg.tracks_batch_size, pretrain_lr=cfg.tracks_lr,
                       pretrain_warmup_epochs=cfg.tracks_warmup_epochs, converge=rule,
                       pretrain_preset=cfg.tracks_preset, held_out_stride=cfg.track_eval_stride)  # fmt: skip


def _registered_step(
    cfg: BenchmarkConfig, out: Path, store: ResultsStore, dataset: Path, data: Step, name: str, progress: bool
) -> Step:
    """A registered upstream stage: trained once (seed 0) into out/<name>, its checkpoint (when small) and
    summary stored in the results folder's upstream/<name>/ and restored from there when the fingerprint matches."""
    spec = upstream_stage(name)
    run_dir = out / name
    config = json.loads(json.dumps(spec.config(stage_budget(cfg))))  # as stored: tuples become lists
    if spec.videos is not None:  # only then: the other stages' fingerprints stay as they were
        config["video_tasks"] = video_tasks(cfg, spec.videos)
    metrics = {"metrics.jsonl": run_dir / "metrics.jsonl", "summary.json": run_dir / "summary.json"}

    def run(resume: bool) -> None:
        summary = spec.run(UpstreamRun(dataset, run_dir, config, resume=resume, progress=progress))
        write_json_atomic(run_dir / "summary.json", {"description": spec.description, "summary": summary})
        checkpoint = spec.checkpoint(run_dir)  # chosen now that it has trained (best/ or last/)
        stored = {"checkpoint": checkpoint, **metrics}
        if (checkpoint / "model.safetensors").stat().st_size > MAX_STORED_CHECKPOINT_BYTES:
            stored.pop("checkpoint")  # too big to commit: only its fingerprint and summary are kept
        store.save_upstream(name, step.fp, stored, {"config": config, "date": date.today().isoformat(),
                                                    "description": spec.description, "summary": summary,
                                                    "checkpoint_dir": checkpoint.relative_to(run_dir).as_posix()})  # fmt: skip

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

    step = Step(name, _with_precision(cfg, config), [data], [run_dir], run, restore, claim=True)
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
        raise FileNotFoundError(f"{sidecar_path(dataset)}: stage {kind!r} trains on point tracks, and {dataset} has "
                                f"none: run `anytraj annotate {dataset}` first")  # fmt: skip
    if out.exists() and any(out.iterdir()) and not resume:
        raise FileExistsError(f"--out {out} is not empty: pass --resume to continue that run, or another --out")
    split = held_out_split(dataset)  # as the benchmark: "all" when nothing is held out (tiny datasets)
    config = json.loads(json.dumps(spec.config(stage_budget(cfg))))
    if spec.videos is not None:
        config["video_tasks"] = video_tasks(cfg, spec.videos)
    with pinned_precision(cfg.precision):
        summary = spec.run(UpstreamRun(dataset, out, config, resume=resume, progress=progress))
        checkpoint = spec.checkpoint(out)
        evaluation = None
        if spec.evaluation is not None:
            evaluation = spec.evaluation.run(checkpoint, dataset, spec.evaluation.config(stage_budget(cfg), split))
            write_json_atomic(out / f"{spec.evaluation.name}.json", evaluation)
    record = {"kind": kind, "description": spec.description, "config": config, "checkpoint": str(checkpoint),
              "summary": summary, "evaluation": spec.evaluation.name if evaluation is not None else None}  # fmt: skip
    write_json_atomic(out / "stage.json", record)
    return {**record, "evaluation_results": evaluation}


def _early_stop(cfg: BenchmarkConfig) -> dict[str, Any]:
    """TrainConfig fields of the budget rule: early stopping under "converge", none under "steps"."""
    if not cfg.converges:
        return {}
    return {"early_stop_patience": cfg.early_stop_patience, "early_stop_min_delta": cfg.early_stop_min_delta}


def _given_checkpoint(cfg: BenchmarkConfig, stage: str) -> str | None:
    """The trained checkpoint stage `stage` takes instead of training (the field its `given_by` names), or None."""
    field_name = upstream_stage(stage).given_by
    return getattr(cfg, field_name) if field_name else None


def _given_fields(cfg: BenchmarkConfig) -> dict[str, str]:
    """field -> checkpoint of every stage-giving BenchmarkConfig field this config sets."""
    fields = {upstream_stage(kind).given_by for kind in registered_upstream()} - {None}
    return {f: getattr(cfg, f) for f in sorted(fields) if getattr(cfg, f)}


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


def _evaluation_step(
    cfg: BenchmarkConfig, out: Path, store: ResultsStore, dataset: Path, stage: Step, split: str
) -> Step:
    """The held-out evaluation a stage declares (`UpstreamStage.evaluation`) of its checkpoint, stored in the
    results folder's upstream/<evaluation name>/."""
    spec = upstream_stage(stage.name)
    evaluation = spec.evaluation
    name = evaluation.name
    path = out / f"{name}.json"
    config = evaluation.config(stage_budget(cfg), split)

    def run(resume: bool) -> None:
        write_json_atomic(path, evaluation.run(spec.checkpoint(out / stage.name), dataset, config))
        store.save_upstream(name, step.fp, {path.name: path}, {"date": date.today().isoformat()})

    def restore() -> bool:
        if store.upstream(name, step.fp) is None:
            return False
        store.restore_upstream(name, {path.name: path})
        return True

    step = Step(name, config, [stage], [path], run, restore, claim=True)
    return step


def _policy_step(
    cfg: BenchmarkConfig,
    out: Path,
    dataset: Path,
    data: Step,
    upstream: dict[str, Step],
    method: Method,
    seed: int,
    split: str,
    progress: bool,
) -> Step:
    from anytraj.policies import policy_config, policy_spec, policy_train_config, train_policy

    run_dir = out / "policies" / f"seed{seed}" / method.name
    length = {"epochs": cfg.policy_epochs} if cfg.converges else {"max_steps": cfg.policy_max_steps}
    recipe = policy_spec(method.policy).training  # the method's own optimizer (e.g. DP's), over the shared lr
    train_cfg = policy_train_config(run_dir, method.policy, **length, batch_size=cfg.policy_batch_size,
                                    lr=None if "lr" in recipe else cfg.policy_lr, seed=seed, progress=progress,
                                    **_early_stop(cfg))  # fmt: skip
    valid_split = split if cfg.converges else None  # the held-out episodes the checkpoint is chosen on
    overrides = {**cfg.policy_overrides, **dict(method.overrides)}
    sources = method.upstream_stages(cfg.policy_preset, cfg.policy_overrides)  # kind -> stage
    labeled = method.labeled_per_task or cfg.labeled_per_task

    def run(resume: bool) -> None:
        resume = resume and (run_dir / "resume" / "training_state.pt").exists()
        checkpoints = {kind: upstream_checkpoint(out, stage) for kind, stage in sources.items()}
        train_policy(method.policy, dataset, train_cfg, upstream=checkpoints, preset=cfg.policy_preset,
                     labeled_per_task=labeled, overrides=overrides, resume=resume,
                     valid_split=valid_split)  # fmt: skip

    # the resolved model config: a changed preset default re-runs the stage like a changed flag
    model = policy_config(method.policy, cfg.policy_preset, **overrides)
    config = {"method": method.name, "policy": method.policy, "model": model.to_dict(),
              "overrides": overrides, "labeled_per_task": labeled, "upstream": sources,
              "preset": cfg.policy_preset, "max_steps": cfg.policy_max_steps, "batch_size": cfg.policy_batch_size,
              "lr": cfg.policy_lr, "seed": seed}  # fmt: skip
    if recipe:  # only where a method has one: the other methods' fingerprints stay what they were
        config["recipe"] = recipe
    if cfg.converges:
        config |= {"max_steps": None, "budget": cfg.budget_rule(), "valid_split": split}
    steps = [data] + [upstream[stage] for stage in sources.values()]
    return Step(f"seed{seed}/{method.name}/train", _with_precision(cfg, config), steps, [run_dir], run)


def policy_checkpoint(cfg: BenchmarkConfig, out: Path, method: str, seed: int) -> Path:
    """The checkpoint of (method, seed) that is evaluated: the one chosen on held-out data under the
    "converge" budget, the last one under "steps"."""
    return out / "policies" / f"seed{seed}" / method / ("best" if cfg.converges else "last")


def _eval_step(
    cfg: BenchmarkConfig,
    out: Path,
    store: ResultsStore,
    method: Method,
    seed: int,
    tasks: list[str],
    train: Step,
    progress: bool,
    log: Callable[[str], None] = print,
) -> Step:
    from anytraj.evaluation.rollout import EvalConfig

    path = out / "evals" / f"seed{seed}" / f"{method.name}.json"
    videos = path.with_name(f"{method.name}_videos")
    eval_cfg = EvalConfig(tasks=tasks, episodes=cfg.eval_episodes, seed=seed, horizon=cfg.horizon,
                          videos=cfg.videos if seed == 0 else 0)  # fmt: skip

    def run(resume: bool) -> None:
        from anytraj.evaluation.rollout import evaluate, format_results, write_results

        checkpoint = policy_checkpoint(cfg, out, method.name, seed)
        result = evaluate(checkpoint, eval_cfg, workers=cfg.workers, video_dir=videos, progress=progress)
        log(f"{method.name}, seed {seed}:\n{format_results(result)}")
        write_results(result, path)

    def restore() -> bool:
        if store.matching(method.name, seed, step.fp) is None:
            return False
        store.restore_eval(method.name, seed, path, videos)
        return True

    step = Step(f"seed{seed}/{method.name}/eval", dataclasses.asdict(eval_cfg), [train], [path, videos], run, restore)
    return step


def _offline_step(
    cfg: BenchmarkConfig,
    out: Path,
    store: ResultsStore,
    dataset: Path,
    method: Method,
    seed: int,
    train: Step,
    split: str,
) -> Step:
    """Held-out action error against the expert (and, for ATM, with the tracks held still)."""
    path = out / "evals" / f"seed{seed}" / f"{method.name}.offline.json"

    def run(resume: bool) -> None:
        from anytraj.evaluation.policy_offline import offline_action_errors

        checkpoint = policy_checkpoint(cfg, out, method.name, seed)
        write_json_atomic(path, {"split": split, "errors": offline_action_errors(checkpoint, dataset, split)})

    def restore() -> bool:
        entry = store.entry(method.name, seed)
        if entry is None or entry.get("offline_fingerprint") != step.fp:
            return False
        store.restore_offline(method.name, seed, path)
        return True

    step = Step(f"seed{seed}/{method.name}/offline", {"split": split}, [train], [path], run, restore)
    return step


def _store_entry(
    cfg: BenchmarkConfig,
    out: Path,
    store: ResultsStore,
    method: Method,
    seed: int,
    train: Step,
    evaluation: Step,
    offline: Step,
    data: Step,
    command: str,
) -> None:
    """Write (method, seed) to the results folder unless it already holds exactly this entry."""
    entry = store.matching(method.name, seed, evaluation.fp)
    if entry is not None and entry.get("offline_fingerprint") == offline.fp:
        return
    info = _store_info(cfg, method, train, evaluation, offline, data, command)
    evals = out / "evals" / f"seed{seed}"
    policy_dir = policy_checkpoint(cfg, out, method.name, seed)
    metrics = policy_dir.parent / "metrics.jsonl"
    if metrics.exists():
        info["training"] = training_summary(metrics)
    store.save_entry(method.name, seed, info, evals / f"{method.name}.json", evals / f"{method.name}.offline.json",
                     evals / f"{method.name}_videos", policy_dir if policy_dir.exists() else None,
                     metrics if metrics.exists() else None)  # fmt: skip


def training_summary(metrics: Path) -> dict[str, Any]:
    """Where a run stopped and why, from its metrics.jsonl: steps, epochs, the validations (epoch, loss), the
    best one (what was evaluated under the "converge" budget) and whether early stopping ended it."""
    entries = [json.loads(line) for line in metrics.read_text().splitlines() if line.strip()]
    valid = [(e["epoch"] + 1, e["valid/loss"]) for e in entries if e.get("valid/loss") is not None]
    best = min(valid, key=lambda v: v[1]) if valid else None
    steps = max((e["step"] for e in entries), default=0)
    epochs = max((e["epoch"] + 1 for e in entries if "epoch" in e), default=0)
    return {"steps": steps, "epochs": epochs, "stopped_early": any(e.get("early_stop") for e in entries),
            "validations": [list(v) for v in valid], "best_epoch": best[0] if best else None,
            "best_valid_loss": best[1] if best else None}  # fmt: skip


def _store_info(
    cfg: BenchmarkConfig, method: Method, train: Step, evaluation: Step, offline: Step, data: Step, command: str
) -> dict[str, Any]:
    """entry.json of a (method, seed): its fingerprints, stage configs and provenance."""
    return {"policy": method.policy, "description": method.description, "overrides": dict(method.overrides),
            "eval_fingerprint": evaluation.fp, "offline_fingerprint": offline.fp, "train_fingerprint": train.fp,
            "protocol_fingerprint": protocol_fingerprint(cfg, data), "train_config": train.config,
            "eval_config": evaluation.config, "date": date.today().isoformat(), "command": command,
            "versions": software_versions()}  # fmt: skip


# ---------------------------------------------------------------------------------------------
# Results


def write_results(
    cfg: BenchmarkConfig,
    out: Path,
    runner: StageRunner,
    methods: list[Method],
    command: str,
    store: ResultsStore,
    planned: dict[tuple[str, int], str],
    protocol: str,
    notes: list[str] | None = None,
    upstream: dict[str, str] | None = None,
) -> dict:
    """results.json + report from the results folder's entries: this run's methods where their entry
    is the one this configuration makes, and other methods' entries made under the same protocol.
    `upstream` (stage -> fingerprint) names this run's upstream stages, whose stored summaries go under
    "pretraining" (with those of stages the other shown methods were trained on)."""
    from anytraj.benchmark.report import write_report

    names = [m.name for m in methods]
    chosen: dict[str, dict[int, dict]] = {}
    left_out = []
    for entry in store.entries():
        name, seed = entry["method"], int(entry["seed"])
        if name in names:
            ok = planned.get((name, seed)) == entry.get("eval_fingerprint")
        else:
            ok = entry.get("protocol_fingerprint") == protocol
        if ok:
            chosen.setdefault(name, {})[seed] = entry
        elif name not in names:
            left_out.append(f"{name} seed {seed}")
    order = [n for n in names if n in chosen] + sorted(n for n in chosen if n not in names)
    results: dict[str, Any] = {
        "name": out.name,
        "command": command,
        "date": date.today().isoformat(),
        "config": cfg.to_dict(),
        "versions": software_versions(),
        "methods": {},
        **{e.results_key: None for e in _stage_evaluations().values()},  # "track_prediction": the track error
        "offline_action_mse": {},  # method -> seed -> {"split", "errors": {task | "all": {"mse", ...}}}
        "stages": runner.stage_times(),
        "protocol_fingerprint": protocol,
    }
    results["notes"] = list(notes or [])
    if left_out:
        results["notes"].append(
            f"Entries of the results folder made under another protocol are not shown: {', '.join(left_out)}."
        )
    without_superseded(results, store)  # the note (the methods shown come from current entries only)
    stale_schema = store.schema_mismatches()
    if stale_schema:
        results["notes"].append(
            f"Entries fingerprinted under another schema than this code's ({FINGERPRINT_SCHEMA}) can never match a "
            f"configuration and are re-made when asked for: {', '.join(stale_schema)}."
        )
    for name in order:
        seeds, offline = {}, {}
        for seed, entry in sorted(chosen[name].items()):
            folder = entry["dir"]
            result = json.loads((folder / "eval.json").read_text())
            tasks = {t: {"episodes": r["episodes"], "successes": r["successes"]} for t, r in result["tasks"].items()}
            videos = [str((folder / e["video"]).relative_to(store.root)) for e in result["episodes"] if e.get("video")]
            seeds[str(seed)] = {"tasks": tasks, "videos": videos}
            offline[str(seed)] = json.loads((folder / "offline.json").read_text())
        results["methods"][name] = {"description": chosen[name][min(chosen[name])].get("description", ""),
                                    "policy": chosen[name][min(chosen[name])].get("policy", name), "seeds": seeds}  # fmt: skip
        results["offline_action_mse"][name] = offline
        training = {str(seed): e["training"] for seed, e in sorted(chosen[name].items()) if e.get("training")}
        if training:  # where each policy stopped (entries made before this record have none)
            results.setdefault("training", {})[name] = training
    for stage, evaluation in _stage_evaluations().items():  # this run's, else the results folder's
        found = out / f"{evaluation.name}.json"
        if not found.exists():
            found = store.upstream_dir(evaluation.name) / f"{evaluation.name}.json"
        if found.exists() and not _given_checkpoint(cfg, stage):  # a given stage is not evaluated
            results[evaluation.results_key] = json.loads(found.read_text())["results"]
    used = {
        stage
        for seeds in chosen.values()
        for e in seeds.values()
        for stage in e["train_config"].get("upstream", {}).values()
    }
    results["pretraining"] = _stage_summaries(store, dict(upstream or {}), used)
    results["health"] = assemble_health(results, store)  # also each entry's health.json
    write_json_atomic(store.root / "results.json", results)
    write_report(results, store.root)
    if store.root.resolve() != out.resolve():  # the run folder gets the same, video links pointing into the store
        here = json.loads(json.dumps(results))
        for entry in here["methods"].values():
            for seed_result in entry["seeds"].values():
                seed_result["videos"] = [os.path.relpath(store.root / v, out) for v in seed_result["videos"]]
        write_json_atomic(out / "results.json", here)
        write_report(here, out)
    return results


def _stage_evaluations() -> dict[str, Any]:
    """stage -> its StageEvaluation, for every registered upstream stage that declares one."""
    return {k: upstream_stage(k).evaluation for k in registered_upstream() if upstream_stage(k).evaluation}


def _given_stage(field_name: str) -> str:
    """'The <stage> stage' that BenchmarkConfig field `field_name` gives."""
    kinds = [k for k in registered_upstream() if upstream_stage(k).given_by == field_name]
    return f"The {', '.join(kinds)} stage"


def _stage_summaries(store: ResultsStore, planned: dict[str, str], used: set[str]) -> dict[str, dict[str, Any]]:
    """stage -> {"description", "summary"} of every stored upstream stage with a summary: those of this run
    when their fingerprint is the planned one, and those the shown entries were trained on."""
    found = {}
    for stage in sorted(set(planned) | used):
        info = store.upstream(stage, planned[stage]) if stage in planned else store.upstream_dir(stage)
        entry = json.loads((info / "entry.json").read_text()) if info and (info / "entry.json").exists() else {}
        if entry.get("summary") is not None:
            found[stage] = {"description": entry.get("description", ""), "summary": entry["summary"]}
    return found


def software_versions() -> dict[str, str]:
    from anytraj.training.precision import inference_precision

    versions = {"python": platform.python_version(), "platform": platform.platform(), "cpu": _cpu_model(),
                "inference_precision": inference_precision()}  # fmt: skip
    for package in ("anytraj", "torch", "mujoco", "metaworld", "numpy", "h5py", "transformers"):
        try:
            versions[package] = metadata.version(package)
        except metadata.PackageNotFoundError:
            versions[package] = "not installed"
    return versions


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()
