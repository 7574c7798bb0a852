"""The benchmark's configuration: every knob (`BenchmarkConfig`), the scale presets and how the API and the
command line resolve them (`benchmark_config`), and what a configuration gives the stages it plans (the budget
a registered upstream stage derives its length from, the checkpoints given instead of trained)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from anytraj.benchmark.methods import method_by_name
from anytraj.config_io import dataclass_from_dict
from anytraj.envs.factory import DEFAULT_ENV
from anytraj.policies.ablations import experiment_methods, registered_ablations
from anytraj.policies.upstream import ConvergeRule, StageBudget, registered_upstream, upstream_stage
from anytraj.training.precision import FIXED_PRECISIONS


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
            raise ValueError(
                f"BenchmarkConfig.method_overrides must map method names to dicts of policy config "
                f"fields, got {self.method_overrides!r}"
            )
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
        return {
            "budget": self.budget,
            "policy_epochs": self.policy_epochs,
            "tracks_epochs": self.tracks_epochs,
            "early_stop_patience": self.early_stop_patience,
            "early_stop_min_delta": self.early_stop_min_delta,
        }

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


def stage_budget(cfg: BenchmarkConfig) -> StageBudget:
    """What this benchmark's scale gives a registered upstream stage (its config derives its length from it)."""
    rule = None
    if cfg.converges:
        rule = ConvergeRule(
            policy_epochs=cfg.policy_epochs, patience=cfg.early_stop_patience, min_delta=cfg.early_stop_min_delta
        )
    return StageBudget(
        labeled_per_task=cfg.labeled_per_task,
        policy_steps=cfg.policy_max_steps,
        policy_batch_size=cfg.policy_batch_size,
        policy_lr=cfg.policy_lr,
        pretrain_steps=cfg.tracks_max_steps,
        pretrain_epochs=cfg.tracks_epochs,
        pretrain_batch_size=cfg.tracks_batch_size,
        pretrain_lr=cfg.tracks_lr,
        pretrain_warmup_epochs=cfg.tracks_warmup_epochs,
        converge=rule,
        pretrain_preset=cfg.tracks_preset,
        held_out_stride=cfg.track_eval_stride,
    )


def early_stop_fields(cfg: BenchmarkConfig) -> dict[str, Any]:
    """TrainConfig fields of the budget rule: early stopping under "converge", none under "steps"."""
    if not cfg.converges:
        return {}
    return {"early_stop_patience": cfg.early_stop_patience, "early_stop_min_delta": cfg.early_stop_min_delta}


def given_checkpoint(cfg: BenchmarkConfig, stage: str) -> str | None:
    """The trained checkpoint stage `stage` takes instead of training (the field its `given_by` names), or None."""
    field_name = upstream_stage(stage).given_by
    return getattr(cfg, field_name) if field_name else None


def given_fields(cfg: BenchmarkConfig) -> dict[str, str]:
    """field -> checkpoint of every stage-giving BenchmarkConfig field this config sets."""
    fields = {upstream_stage(kind).given_by for kind in registered_upstream()} - {None}
    return {f: getattr(cfg, f) for f in sorted(fields) if getattr(cfg, f)}


def with_precision(cfg: BenchmarkConfig, config: dict[str, Any]) -> dict[str, Any]:
    """`config` with the protocol's precision when it is not fp32. Every entry committed before precision was
    pinned ran fp32 (their recorded `inference_precision`), so their fingerprints stay valid; a stage that
    trains or infers records it, and what builds on it inherits the change through its fingerprint."""
    return config if cfg.precision == "fp32" else {**config, "precision": cfg.precision}
