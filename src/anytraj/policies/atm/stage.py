"""The track transformer as ATM's upstream stages: trained once (seed 0) on the videos, then evaluated on the
held-out episodes against "every point stays where it is".

Four stages share this code and differ only in their model overrides or videos:

  track_transformer                every episode's video (what ATM, ATM-DP and the ablations read)
  track_transformer_nomask         the same without the image-masking objective (the masking ablation)
  track_transformer_own_videos     only the evaluated tasks' videos   (the videos ablation, cross-embodiment)
  track_transformer_other_videos   only the dataset's other tasks' videos (e.g. another arm's)

Their configs are exactly what the benchmark's own stage code fingerprinted before this registry held them
(the preset, its overrides, the resolved model config, the training config without paths), so the committed
results stay current (tests/test_benchmark.py checks the mw10 ones).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from functools import cache
from pathlib import Path
from typing import Any

from anytraj.policies.upstream import StageBudget, StageEvaluation, UpstreamRun

# stage -> (model overrides, videos): see the module docstring
TRACK_STAGES: dict[str, tuple[dict[str, Any], str | None]] = {
    "track_transformer": ({}, None),
    "track_transformer_nomask": ({"mask_ratio": 0.0}, None),
    "track_transformer_own_videos": ({}, "evaluated"),
    "track_transformer_other_videos": ({}, "other"),
}
# The benchmark field that hands the main stage a trained track transformer instead (what `make demo` uses).
GIVEN_BY = "tracks_checkpoint"


def stage_config(budget: StageBudget, model_overrides: dict[str, Any]) -> dict[str, Any]:
    """The stage's config: the pre-training budget (by the converge rule when the benchmark trains by it: the
    epoch count becomes a cap), the preset and its overrides, the resolved model config."""
    from anytraj.models.configuration_track_transformer import config_from_preset
    from anytraj.models.training_track_transformer import track_train_config

    early_stop = {}
    if budget.converge is not None:
        # Chosen on the held-out track error, the policies' input: the image term's validation is a reconstruction
        # of unmasked patches (no masking at validation), which rises as the masked objective trains.
        early_stop = {
            "early_stop_patience": budget.converge.patience,
            "early_stop_min_delta": budget.converge.min_delta,
            "select_on": "track_loss",
        }
    train_cfg = track_train_config(
        "",
        epochs=budget.pretrain_epochs,
        max_steps=budget.pretrain_steps,
        batch_size=budget.pretrain_batch_size,
        lr=budget.pretrain_lr,
        warmup_epochs=budget.pretrain_warmup_epochs,
        seed=0,
        **early_stop,
    )
    train = {k: v for k, v in train_cfg.to_dict().items() if k not in ("out_dir", "progress")}  # no paths
    model = config_from_preset(budget.pretrain_preset, **model_overrides).to_dict()  # preset defaults included
    return {"preset": budget.pretrain_preset, "overrides": dict(model_overrides), "model": model, "train": train}


@cache  # one function per stage, so that registering a stage again finds it equal
def config_of(stage: str) -> Callable[[StageBudget], dict[str, Any]]:
    """The config function of one of TRACK_STAGES."""
    overrides = TRACK_STAGES[stage][0]
    return lambda budget: stage_config(budget, overrides)


def run_stage(run: UpstreamRun) -> dict[str, Any]:
    """Train (or resume) into run.run_dir on every video, or on config["video_tasks"]'s; the held-out summary."""
    from anytraj.models.training_track_transformer import train_track_transformer
    from anytraj.training.config import TrainConfig

    config = run.config
    train_cfg = TrainConfig.from_dict({**config["train"], "out_dir": str(run.run_dir), "progress": run.progress})
    resume = run.resume and (run.run_dir / "resume" / "training_state.pt").exists()
    train_track_transformer(
        run.dataset,
        train_cfg,
        preset=config["preset"],
        model_overrides=config["overrides"],
        resume=resume,
        tasks=config.get("video_tasks"),
    )
    return held_out_summary(run.run_dir / "metrics.jsonl", train_cfg.select_on)


def held_out_summary(metrics: Path, select_on: str = "loss") -> dict[str, Any] | None:
    """The best validation of a run by its selection metric (the checkpoint handed on): its held-out loss and
    track error."""
    rows = [json.loads(line) for line in metrics.read_text().splitlines() if line.strip()]
    valid = [r for r in rows if r.get(f"valid/{select_on}") is not None]
    if not valid:
        return None
    best = min(valid, key=lambda r: r[f"valid/{select_on}"])
    metrics_out = {"held-out loss": best["valid/loss"], "validations": len(valid), "best epoch": best["epoch"] + 1}
    if select_on != "loss":
        metrics_out[f"held-out {select_on.replace('_', ' ')}"] = best[f"valid/{select_on}"]
    if best.get("valid/track_l2_px") is not None:
        metrics_out["held-out track error (px)"] = best["valid/track_l2_px"]
    note = (
        "The track transformer's loss and mean track error (pixels, visible future points) on the held-out "
        "episodes at its best validation, the checkpoint the policies read."
    )
    return {"metrics": metrics_out, "note": note}


def evaluation_config(budget: StageBudget, split: str) -> dict[str, Any]:
    return {"stride": budget.held_out_stride, "split": split}


def run_evaluation(checkpoint: Path, dataset: Path, config: dict[str, Any]) -> dict[str, Any]:
    """Predicted vs true tracks on the held-out episodes (`anytraj eval-tracks`'s numbers)."""
    from anytraj.models.evaluation_track_transformer import evaluate_checkpoint

    return evaluate_checkpoint(checkpoint, dataset, config["split"], stride=config["stride"])


TRACK_EVALUATION = StageEvaluation(
    name="track_eval", config=evaluation_config, run=run_evaluation, results_key="track_prediction"
)
