"""Where rank 0 sends metrics: out_dir/metrics.jsonl, TensorBoard (out_dir/tb) and, opt-in, wandb."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from anytraj.training.config import TrainConfig


class MetricLoggers:
    def __init__(self, cfg: TrainConfig, out_dir: Path, resume_step: int | None) -> None:
        out_dir.mkdir(parents=True, exist_ok=True)
        # A fresh run starts a fresh file; a resumed one appends.
        self.jsonl = open(out_dir / "metrics.jsonl", "a" if resume_step is not None else "w")  # noqa: SIM115
        self.tb = None
        if cfg.tensorboard:
            from torch.utils.tensorboard import SummaryWriter  # slow import, only when asked

            # purge_step hides events a resumed run is about to redo (logged after the resume point).
            self.tb = SummaryWriter(str(out_dir / "tb"), purge_step=resume_step)
        self.wandb = None
        if cfg.wandb:
            try:
                import wandb
            except ImportError as e:
                raise RuntimeError("TrainConfig.wandb=True but wandb is not installed: pip install wandb") from e
            self.wandb = wandb.init(project=cfg.wandb_project, dir=str(out_dir), config=cfg.to_dict())

    def log(self, entry: dict[str, Any]) -> None:
        """entry = {"step": int, "epoch": int, "<group>/<name>": float, ...}."""
        self.jsonl.write(json.dumps(entry) + "\n")
        self.jsonl.flush()
        step = entry["step"]
        scalars = {k: v for k, v in entry.items() if k not in ("step", "epoch")}
        if self.tb is not None:
            for k, v in scalars.items():
                self.tb.add_scalar(k, v, step)
        if self.wandb is not None:
            self.wandb.log(scalars, step=step)

    def close(self) -> None:
        self.jsonl.close()
        if self.tb is not None:
            self.tb.close()
        if self.wandb is not None:
            self.wandb.finish()
