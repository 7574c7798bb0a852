"""The training configuration: one dataclass shared by every model of the project.

Defaults follow the paper's track-transformer recipe (AdamW, lr 1e-4, wd 1e-4, cosine with
5 warm-up epochs, gradient clip 10); the policy recipe overrides lr, grad_clip and batch_size.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Literal

from anytraj.config_io import dataclass_from_dict

PRECISIONS = ("auto", "fp32", "bf16")


@dataclass
class TrainConfig:
    # Where checkpoints ("best", "last", "resume"), TensorBoard logs ("tb") and metrics.jsonl go.
    out_dir: str = "runs/train"
    # Passes over the training set. Ignored when max_steps is set.
    epochs: int = 100
    # Total optimizer steps; when set it replaces epochs and the cosine schedule spans it.
    max_steps: int | None = None
    # GLOBAL batch: summed over all processes; each rank takes batch_size / world_size samples.
    batch_size: int = 64
    # AdamW peak learning rate (reached at the end of warm-up).
    lr: float = 1e-4
    # AdamW decoupled weight decay, applied to every trainable parameter.
    weight_decay: float = 1e-4
    # AdamW (beta1, beta2).
    betas: tuple[float, float] = (0.9, 0.999)
    # Linear warm-up length in epochs (fractions allowed), converted to steps with the number of
    # steps per epoch. The paper warms up for 5 epochs.
    warmup_epochs: float = 5.0
    # Warm-up length in optimizer steps; when set it replaces warmup_epochs.
    warmup_steps: int | None = None
    # The cosine decays from lr to min_lr_ratio * lr at the last step.
    min_lr_ratio: float = 0.0
    # Max global L2 norm of the gradients (clip_grad_norm_); None disables clipping.
    grad_clip: float | None = 10.0
    # "fp32", "bf16" (autocast), or "auto": bf16 on CUDA when supported; on CPU bf16 only when a
    # forward+backward of a real batch measures clearly faster than fp32 at startup.
    precision: Literal["auto", "fp32", "bf16"] = "auto"
    # "cpu", "cuda", "cuda:1", ...; None picks CUDA when available, else CPU. Under a launcher,
    # "cuda" means this process's LOCAL_RANK device.
    device: str | None = None
    # DataLoader worker processes (0 loads in the main process).
    num_workers: int = 0
    # Seeds the sample order (epoch e shuffles with seed + e) and the global RNGs (dropout):
    # process r seeds torch, numpy and random with seed + r.
    seed: int = 0
    # Log the training metrics (averaged over the last log_every steps and all ranks) every this many steps.
    log_every: int = 50
    # Validate every this many epochs (and always at the end of training).
    eval_every_epochs: int = 1
    # Early stopping, the benchmark's budget rule: stop once this many validations in a row have not
    # lowered the validation loss by early_stop_min_delta (relative) below the last loss that did, so
    # `epochs` (or max_steps) is a cap. None trains the whole budget. Needs a validation set.
    early_stop_patience: int | None = None
    # The relative improvement that counts (0.01: 1 % lower). Any lower loss still replaces best/.
    early_stop_min_delta: float = 0.01
    # The validation metric best/ and early stopping go by (lower is better): "loss" is the training objective;
    # a model trained with an auxiliary loss may be selected on its main term (the track transformer: "track_loss").
    select_on: str = "loss"
    # Also keep the weights at the end of these epochs (counted from 1) as out_dir/epoch_NNNN/: a learning-curve
    # study evaluates a policy at several budgets from one run instead of training it once per budget.
    snapshot_epochs: tuple[int, ...] = ()
    # Save the resume point (model + optimizer + schedule + RNG states) every this many steps,
    # besides every epoch end; None saves only at epoch ends.
    save_every_steps: int | None = 1000
    # DistributedDataParallel's find_unused_parameters, for models whose forward skips parameters.
    find_unused_parameters: bool = False
    # Write TensorBoard scalars to out_dir/tb.
    tensorboard: bool = True
    # Also log to Weights & Biases (opt-in; needs `pip install wandb`).
    wandb: bool = False
    # The Weights & Biases project name.
    wandb_project: str = "anytraj"
    # Show a tqdm progress bar (rank 0 only).
    progress: bool = True

    def __post_init__(self) -> None:
        self.betas = tuple(float(b) for b in self.betas)  # JSON gives a list back
        self.snapshot_epochs = tuple(self.snapshot_epochs)
        if any(isinstance(e, bool) or not isinstance(e, int) or e < 1 for e in self.snapshot_epochs) or list(
            self.snapshot_epochs
        ) != sorted(set(self.snapshot_epochs)):
            raise ValueError(f"snapshot_epochs must be increasing epoch numbers >= 1, got {list(self.snapshot_epochs)}")
        if len(self.betas) != 2:
            raise ValueError(f"betas must hold two numbers, got {self.betas}")
        if self.precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {PRECISIONS}, got {self.precision!r}")
        positive = {"epochs": self.epochs, "batch_size": self.batch_size, "log_every": self.log_every}
        positive["eval_every_epochs"] = self.eval_every_epochs
        for name, value in positive.items():
            if value < 1:
                raise ValueError(f"{name} must be >= 1, got {value}")
        if not 0.0 <= self.early_stop_min_delta < 1.0:
            raise ValueError(f"early_stop_min_delta must be in [0, 1), got {self.early_stop_min_delta}")
        for name in ("max_steps", "save_every_steps", "early_stop_patience"):
            value = getattr(self, name)
            if value is not None and value < 1:
                raise ValueError(f"{name} must be >= 1 or None, got {value}")
        if self.warmup_epochs < 0 or (self.warmup_steps is not None and self.warmup_steps < 0):
            raise ValueError("warm-up length must be >= 0")
        if self.lr <= 0 or self.weight_decay < 0 or not 0.0 <= self.min_lr_ratio <= 1.0:
            raise ValueError("need lr > 0, weight_decay >= 0 and 0 <= min_lr_ratio <= 1")
        if self.grad_clip is not None and self.grad_clip <= 0:
            raise ValueError(f"grad_clip must be > 0 or None, got {self.grad_clip}")
        if not self.select_on:
            raise ValueError("select_on must name a validation metric, e.g. 'loss'")
        if self.num_workers < 0:
            raise ValueError(f"num_workers must be >= 0, got {self.num_workers}")

    def to_dict(self) -> dict[str, Any]:
        """As recorded in checkpoints and stage fingerprints. Early stopping is left out while off: its fields
        came after results were committed, whose fingerprints must stay valid (from_dict fills them in); so
        is the selection metric while it is the loss."""
        d = dataclasses.asdict(self)
        d["betas"] = list(self.betas)
        if self.early_stop_patience is None:
            del d["early_stop_patience"], d["early_stop_min_delta"]
        if self.select_on == "loss":
            del d["select_on"]  # likewise: the default leaves earlier fingerprints valid
        if self.snapshot_epochs:
            d["snapshot_epochs"] = list(self.snapshot_epochs)
        else:
            del d["snapshot_epochs"]  # likewise
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        fields = {
            **d,
            "betas": tuple(d.get("betas", cls.betas)),
            "snapshot_epochs": tuple(d.get("snapshot_epochs", ())),
        }
        return dataclass_from_dict(cls, fields, check_types=False)
