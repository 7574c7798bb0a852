"""Upstream stages by kind: how the model a policy is built on gets trained (e.g. VPT's inverse
dynamics model, R3M's pre-trained image encoder).

A policy declares the kinds it needs (`PolicyNeeds.upstream`); the folder that defines a kind
registers, next to its policy, how to make it:

    register_upstream(UpstreamStage(
        kind="inverse_dynamics",
        description="inverse dynamics model on the labeled episodes, pseudo-labels the videos",
        config=idm_stage_config,   # StageBudget -> the stage's config (JSON; its fingerprint)
        run=train_idm_stage,       # UpstreamRun -> trains into run.run_dir; returns a summary dict
        checkpoint=idm_checkpoint, # run_dir -> the checkpoint folder a policy gets under this kind
    ))

The benchmark turns each registered kind into one cached stage (trained once, seed 0): its
fingerprint is the config's, its checkpoint is stored in a results folder's `upstream/<kind>/`
when small and restored from there when the fingerprint matches, and the summary the run returns
(a few held-out numbers) is stored beside it for the report. The budget comes from the
benchmark's scale (`StageBudget`), so a tiny benchmark makes tiny stages.

A stage may also declare which videos it learns from (`videos`), that it trains on the dataset's
point tracks (`reads_tracks`: the benchmark then annotates), a benchmark field that can hand it a
trained checkpoint instead (`given_by`), and a held-out evaluation run as its own cached step
(`evaluation`). ATM's track transformer uses all four (policies/atm/stage.py).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any


@dataclass(frozen=True)
class ConvergeRule:
    """The benchmark's "converge" budget rule, as an upstream stage applies it: train by epochs up to a cap,
    validate on held-out data after every due epoch, stop once `patience` validations in a row have not
    lowered the held-out loss by `min_delta` (relative), and hand on the best checkpoint (best/)."""

    policy_epochs: int  # the cap of a stage that, like the policies, trains on the labeled episodes
    patience: int
    min_delta: float

    def train_fields(self, epochs: int, eval_every_epochs: int = 1) -> dict[str, Any]:
        """TrainConfig fields of a stage trained by the rule up to `epochs`, validated every `eval_every_epochs`."""
        fields = {
            "epochs": epochs,
            "max_steps": None,
            "early_stop_patience": self.patience,
            "early_stop_min_delta": self.min_delta,
        }
        return fields if eval_every_epochs == 1 else {**fields, "eval_every_epochs": eval_every_epochs}


def chosen_checkpoint(run_dir: Path) -> Path:
    """The checkpoint a stage hands on: best/ when it was validated (the converge rule), else last/."""
    best = run_dir / "best"
    return best if (best / "config.json").exists() else run_dir / "last"


@dataclass(frozen=True)
class StageBudget:
    """What a benchmark's scale gives an upstream stage (filled from its BenchmarkConfig)."""

    labeled_per_task: int  # action-labeled episodes per task (the policies' own)
    policy_steps: int  # the policies' optimizer steps, batch and learning rate
    policy_batch_size: int
    policy_lr: float
    pretrain_steps: int | None  # the track transformer's: steps (None = by epochs), epochs, batch, lr, warm-up
    pretrain_epochs: int
    pretrain_batch_size: int
    pretrain_lr: float
    pretrain_warmup_epochs: float
    # The "converge" rule when the benchmark trains by it; None: the fixed lengths above (a stage's config, and so
    # its fingerprint, is then what it was before the rule existed).
    converge: ConvergeRule | None = None
    pretrain_preset: str = "small"  # the video pre-training's model preset (the track transformer's)
    held_out_stride: int = 8  # a stage evaluation's query frames this far apart on the held-out episodes


@dataclass(frozen=True)
class UpstreamRun:
    """One run of a stage: train on `dataset` into `run_dir` with the stage's `config`."""

    dataset: Path
    run_dir: Path
    config: dict[str, Any]
    resume: bool = False
    progress: bool = True


@dataclass(frozen=True)
class StageEvaluation:
    """A held-out evaluation of a stage's checkpoint, run as its own cached step once the stage has trained (the
    track transformer's track error against "every point stays where it is"). The benchmark writes what `run`
    returns to `<name>.json` in the run folder, stores it in the results folder's `upstream/<name>/`, and puts its
    "results" in results.json under `results_key`."""

    name: str
    # (budget, the held-out split) -> the evaluation's config (JSON; its fingerprint)
    config: Callable[[StageBudget, str], dict[str, Any]]
    # (checkpoint, dataset, config) -> {"results": ..., ...}
    run: Callable[[Path, Path, dict[str, Any]], dict[str, Any]]
    results_key: str


# Which videos a stage may learn from (UpstreamStage.videos): the evaluated tasks' only, or only the given
# dataset's other tasks' (e.g. another arm doing the same task). None: every episode's.
VIDEO_SUBSETS = ("evaluated", "other")


@dataclass(frozen=True)
class UpstreamStage:
    kind: str
    description: str
    # budget -> the stage's full config (model, training, data choices); JSON-serializable: it is
    # the stage's fingerprint, so everything that changes the result must be in it.
    config: Callable[[StageBudget], dict[str, Any]]
    # trains (or resumes) into run.run_dir; returns a summary for the report, e.g.
    # {"metrics": {"held-out MSE": 0.1, ...}, "note": "..."}, or None.
    run: Callable[[UpstreamRun], dict[str, Any] | None]
    # run_dir -> the checkpoint folder passed to the policy's build_training under `kind` (called once the stage
    # has run: it may choose best/ or last/).
    checkpoint: Callable[[Path], Path]
    # One of VIDEO_SUBSETS: the benchmark resolves it into the task list config["video_tasks"]. None: all videos.
    videos: str | None = None
    reads_tracks: bool = False  # trains on the dataset's point tracks: the benchmark annotates the dataset for it
    # A BenchmarkConfig field that may name a trained checkpoint (a folder holding a `model_type` model) to use
    # instead of training: it is copied into run_dir/best, fingerprinted by its weights, and not evaluated.
    given_by: str | None = None
    model_type: str | None = None
    evaluation: StageEvaluation | None = None

    def __post_init__(self) -> None:
        if self.videos is not None and self.videos not in VIDEO_SUBSETS:
            raise ValueError(f"upstream {self.kind!r}: videos {self.videos!r}, expected one of {VIDEO_SUBSETS}")


_STAGES: dict[str, UpstreamStage] = {}


def register_upstream(stage: UpstreamStage) -> UpstreamStage:
    """Make `stage.kind` a stage the benchmark can train. Registering the same stage again is a no-op."""
    known = _STAGES.get(stage.kind)
    if known is not None and known != stage:
        raise ValueError(f"upstream kind {stage.kind!r} is already registered ({known.description!r})")
    _STAGES[stage.kind] = stage
    return stage


def unregister_upstream(kind: str) -> None:
    """Forget a registered stage (a test's toy stage); unknown kinds are ignored."""
    _STAGES.pop(kind, None)


def registered_upstream() -> list[str]:
    return sorted(_STAGES)


def upstream_stage(kind: str) -> UpstreamStage:
    if kind not in _STAGES:
        raise ValueError(f"no upstream stage is registered for {kind!r}; registered: {registered_upstream()}")
    return _STAGES[kind]


def require_upstream(upstream: dict[str, Path], kind: str, policy: str) -> Path:
    """The checkpoint of `kind` among a policy's upstream checkpoints, or an error that names what is missing."""
    path = upstream.get(kind)
    if path is None:
        raise ValueError(
            f"policy {policy!r} needs an upstream {kind!r} checkpoint (got {sorted(upstream) or 'none'}); "
            f"`anytraj benchmark` trains it, or pass one with --upstream {kind}=PATH"
        )
    from anytraj.training.checkpoint import CheckpointError, check_folder

    try:
        check_folder(path)
    except CheckpointError as e:
        raise CheckpointError(f"policy {policy!r}: its upstream {kind!r} checkpoint: {e}") from None
    return Path(path)
