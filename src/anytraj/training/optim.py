"""AdamW and the per-step learning-rate schedule: linear warm-up, then cosine decay."""

from __future__ import annotations

import math

import torch
from torch import nn

from anytraj.training.config import TrainConfig


def make_optimizer(model: nn.Module, cfg: TrainConfig) -> torch.optim.AdamW:
    """AdamW over the trainable parameters (frozen sub-models, e.g. a policy's track transformer, stay out)."""
    params = [p for p in model.parameters() if p.requires_grad]
    if not params:
        raise ValueError(f"{type(model).__name__} has no trainable parameters")
    return torch.optim.AdamW(params, lr=cfg.lr, betas=cfg.betas, weight_decay=cfg.weight_decay)


def schedule_steps(cfg: TrainConfig, steps_per_epoch: int) -> tuple[int, int]:
    """(warm-up steps, total steps). Fractional warmup_epochs round to the nearest step."""
    total = cfg.max_steps if cfg.max_steps is not None else cfg.epochs * steps_per_epoch
    warmup = cfg.warmup_steps if cfg.warmup_steps is not None else round(cfg.warmup_epochs * steps_per_epoch)
    return warmup, total


def lr_factor(step: int, warmup_steps: int, total_steps: int, min_lr_ratio: float = 0.0) -> float:
    """Multiplier of the peak lr for the update with 0-based index `step`.

    Warm-up: (step + 1) / warmup_steps, so the first update already moves (lr / warmup) and
    update warmup_steps - 1 runs at the peak. Then a half cosine from 1 down to min_lr_ratio,
    reached at the last update (total_steps - 1); later steps stay there.
    """
    if step < warmup_steps:
        return (step + 1) / warmup_steps
    decay_steps = max(1, total_steps - 1 - warmup_steps)
    progress = min(1.0, (step - warmup_steps) / decay_steps)
    return min_lr_ratio + (1.0 - min_lr_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))


def make_scheduler(
    optimizer: torch.optim.Optimizer, warmup_steps: int, total_steps: int, min_lr_ratio: float = 0.0
) -> torch.optim.lr_scheduler.LambdaLR:
    """LambdaLR stepped once per optimizer step.

    A plain lambda on purpose: LambdaLR's state_dict stores nothing for functions, so a resumed
    run keeps the schedule of its own config and only takes the step counter from the state.
    """
    return torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda step: lr_factor(step, warmup_steps, total_steps, min_lr_ratio)
    )
