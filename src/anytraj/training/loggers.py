"""Where rank 0 sends metrics: out_dir/metrics.jsonl, TensorBoard (out_dir/tb) and, opt-in, wandb."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from anytraj.atomic import write_text_atomic
from anytraj.training.config import TrainConfig

METRICS_FILE = "metrics.jsonl"


class MetricLoggers:
    """`resume_step` None: a fresh run, a fresh metrics.jsonl. Otherwise the file is first cut back to
    what was logged up to the resume point (its first `resume_entries` entries when the resume point
    recorded that count, and never an entry past `resume_step` or a torn last line), then appended
    to: the steps a resumed run replays appear once. `entries` counts the file's entries."""

    def __init__(
        self, cfg: TrainConfig, out_dir: Path, resume_step: int | None, resume_entries: int | None = None
    ) -> None:
        out_dir.mkdir(parents=True, exist_ok=True)
        path = out_dir / METRICS_FILE
        self.entries = 0
        if resume_step is not None:
            self.entries = truncate_metrics(path, resume_step, resume_entries)
        self.jsonl = open(path, "a" if resume_step is not None else "w")  # noqa: SIM115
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
        self.entries += 1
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


def truncate_metrics(path: Path, step: int, entries: int | None = None) -> int:
    """Cut `path` (metrics.jsonl) back, atomically, to its leading entries logged up to `step`: at
    most `entries` of them when given, none past a torn or unreadable line. Returns how many remain."""
    if not path.exists():
        return 0
    kept = []
    for line in path.read_text().splitlines():
        if entries is not None and len(kept) >= entries:
            break
        try:
            entry = json.loads(line)
        except json.JSONDecodeError:
            break  # a line torn by a kill: it and anything after it are not trusted
        if not isinstance(entry, dict) or not isinstance(entry.get("step"), int) or entry["step"] > step:
            break
        kept.append(line + "\n")
    write_text_atomic(path, "".join(kept))
    return len(kept)
