"""The one training loop for every model of the project (track transformer, policies, baselines).

    result = train(model, train_set, valid_set, TrainConfig(...), checkpoint_extra={"norm_stats": ...})

A model is an nn.Module whose `forward(batch) -> (loss, metrics)` and whose `config` dataclass
is registered with `register_model`. Datasets are map-style and return dicts of tensors; they
draw augmentation randomness from (seed, epoch, index) themselves and may define
`set_epoch(epoch)`, so the loop only makes the sample ORDER deterministic.

Files under cfg.out_dir (written by rank 0 only):
    best/      lowest validation loss so far (model.safetensors + config.json); what evaluation and
               downstream stages use when there is a validation set
    last/      the end of the latest epoch
    epoch_NNNN/  the end of epoch NNNN (from 1), for each of cfg.snapshot_epochs (a learning-curve study)
    resume/    the resume point: model.safetensors + config.json + training_state.pt, one
               folder renamed into place so weights and optimizer state can never disagree
    tb/, metrics.jsonl (cut back to the resume point on resume, so that no step appears twice)

A killed write (SIGKILL, power loss) can leave `.<name>.tmp-<pid>-<id>` or `.<name>.old` beside
best/last/resume; every run (fresh or resumed) first removes those no live process is writing.

Batches are read one or two ahead on a background thread (training/prefetch.py; ANYTRAJ_PREFETCH=0 reads
them inline), which overlaps loading with the step's kernels and changes no number.

Resume replays the run exactly: the sample order is a function of (seed, epoch, batch), the
optimizer, schedule and every rank's RNG states (dropout) are restored, so on CPU a resumed
run ends with the same bits as an uninterrupted one.

The same script runs under `torchrun --nproc_per_node N` or `accelerate launch`: each process
takes its strided share of every global batch, the model is wrapped in DistributedDataParallel,
logged and validation metrics are averaged over all ranks.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from contextlib import closing
from dataclasses import dataclass, field
from itertools import islice
from pathlib import Path
from typing import Any

import torch
from torch import nn
from torch.utils.data import DataLoader, Dataset, default_collate
from tqdm.auto import tqdm

from anytraj.atomic import atomic_folder, remove_stale_temporaries
from anytraj.training import distributed
from anytraj.training.checkpoint import (
    TRAINING_STATE_FILE,
    TrainingState,
    load_training_state,
    load_weights,
    model_type_of,
    read_config,
    save_checkpoint,
    save_training_state,
    unwrap_model,
    write_checkpoint_files,
)
from anytraj.training.config import TrainConfig
from anytraj.training.distributed import DistEnv, ShardedBatchSampler
from anytraj.training.interrupts import StepBoundaryInterrupts
from anytraj.training.loggers import METRICS_FILE, MetricLoggers
from anytraj.training.optim import make_optimizer, make_scheduler, schedule_steps
from anytraj.training.precision import autocast, resolve_precision
from anytraj.training.prefetch import prefetch_depth, prefetched
from anytraj.training.rng import capture_rng_states, preserved_global_state, restore_rng_states, seed_everything

logger = logging.getLogger(__name__)

BEST_DIR, LAST_DIR, RESUME_DIR = "best", "last", "resume"


def snapshot_dir(epoch: int) -> str:
    """The folder that keeps the weights at the end of `epoch` (from 1), e.g. "epoch_0008"."""
    return f"epoch_{epoch:04d}"


# Called after every optimizer step with (step, that step's metrics incl. "loss"); may raise
# (a KeyboardInterrupt from here is handled like Ctrl-C).
StepCallback = Callable[[int, dict[str, float]], None]
# Validates the weights saved in a checkpoint folder: -> metrics, "loss" among them (lower is better).
Validator = Callable[[Path], dict[str, float]]


@dataclass
class TrainResult:
    best_path: Path | None  # out_dir/best, or None when there was no validation
    last_path: Path  # out_dir/last
    resume_path: Path  # out_dir/resume
    final_metrics: dict[str, float]  # the last logged train/* and valid/* values
    history: list[dict[str, Any]] = field(default_factory=list)  # every log entry of this call
    step: int = 0  # optimizer steps done in total
    precision: str = "fp32"  # what was trained with ("auto" resolved)
    best_metric: float | None = None  # the lowest validation loss, the one best/ holds
    stopped_early: bool = False  # the early-stopping rule ended the run before its cap
    epochs: float = 0.0  # passes over the training set done in total (steps / steps per epoch)


@dataclass
class _Point:
    """A step boundary: what a resume point must hold to replay the run from there."""

    step: int
    epoch: int
    batch_in_epoch: int
    rng: dict[str, Any]


def train(
    model: nn.Module,
    train_set: Dataset,
    valid_set: Dataset | None,
    cfg: TrainConfig,
    checkpoint_extra: dict[str, Any] | None = None,
    resume: bool = False,
    *,
    on_step: StepCallback | None = None,
    validate: Validator | None = None,
) -> TrainResult:
    """Train `model` in place; see the module docstring. Seeds the global RNGs (seed + rank).

    `checkpoint_extra` goes into every checkpoint's config.json (normalization stats, dataset
    metadata, env/suite, ...); the loop adds its own record under the key "training".
    `resume=True` continues from out_dir/resume (FileNotFoundError when there is none).
    `validate`, instead of `valid_set`, validates each due epoch from its saved weights: it gets the
    last/ folder and returns metrics with a "loss" that best/ and early stopping go by (one process only).
    The caller's global RNG states and torch thread count are restored on return.
    """
    with preserved_global_state():
        return _train(model, train_set, valid_set, cfg, checkpoint_extra, resume, on_step, validate)


def _train(
    model: nn.Module,
    train_set: Dataset,
    valid_set: Dataset | None,
    cfg: TrainConfig,
    checkpoint_extra: dict[str, Any] | None,
    resume: bool,
    on_step: StepCallback | None,
    validate: Validator | None,
) -> TrainResult:
    if valid_set is not None and validate is not None:
        raise ValueError("give a validation set or a validate function, not both")
    if cfg.early_stop_patience is not None and valid_set is None and validate is None:
        raise ValueError("early_stop_patience needs a validation set: there is none to stop on")
    env = distributed.detect()
    if validate is not None and env.is_distributed:
        raise ValueError("a validate function runs in one process: validate with a valid_set under DDP")
    device = distributed.pick_device(cfg.device, env)
    distributed.init_process_group(env, device)
    model_type_of(model)  # fail now, not at the first save, if the model is not registered
    extra = dict(checkpoint_extra or {})
    if "training" in extra:
        raise ValueError('checkpoint_extra must not use the key "training": the loop writes it')

    steps_per_epoch = len(train_set) // cfg.batch_size
    if steps_per_epoch == 0:
        raise ValueError(f"the training set ({len(train_set)} samples) is smaller than one batch ({cfg.batch_size})")
    warmup, total = schedule_steps(cfg, steps_per_epoch)
    sampler = ShardedBatchSampler(
        len(train_set), cfg.batch_size, seed=cfg.seed, rank=env.rank, world_size=env.world_size
    )  # also checks that the global batch divides over the processes

    model.to(device)
    optimizer = make_optimizer(model, cfg)
    scheduler = make_scheduler(optimizer, warmup, total, cfg.min_lr_ratio)
    sample_order = {"num_samples": len(train_set), "batch_size": cfg.batch_size, "seed": cfg.seed}
    if env.is_main:
        kept = (BEST_DIR, LAST_DIR, RESUME_DIR, METRICS_FILE, *map(snapshot_dir, cfg.snapshot_epochs))
        for stale in remove_stale_temporaries(Path(cfg.out_dir), kept):
            logger.warning("cleaned up %s, left by an interrupted write", stale)
    distributed.barrier(env)  # a restored `.resume.old` is in place before any rank reads resume/
    state, precision = TrainingState(), None
    if resume:
        state = _load_resume_point(Path(cfg.out_dir), model, optimizer, scheduler, sample_order)
        # The measured choice is kept: re-measuring could flip it and break the exact replay.
        precision = state.extra.get("precision") if cfg.precision == "auto" else cfg.precision
    if precision is None:
        measure = cfg.precision == "auto" and device.type == "cpu"  # only CPU "auto" times a real batch
        batch = _first_batch(train_set, sampler, state.epoch) if measure else None
        precision = resolve_precision(cfg.precision, model, batch, device, env)

    wrapped = model
    if env.is_distributed:
        wrapped = nn.parallel.DistributedDataParallel(
            model,
            device_ids=[device.index] if device.type == "cuda" else None,
            find_unused_parameters=cfg.find_unused_parameters,
        )
    loop = _Loop(cfg, env, device, wrapped, train_set, valid_set, sampler, optimizer, scheduler, total, precision)
    loop.extra, loop.sample_order, loop.validate = extra, sample_order, validate
    return loop.run(state, resume, on_step)


def _load_resume_point(
    out_dir: Path,
    model: nn.Module,
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler,
    sample_order: dict[str, int],
) -> TrainingState:
    folder = out_dir / RESUME_DIR
    if not (folder / TRAINING_STATE_FILE).is_file():
        old = out_dir / f".{RESUME_DIR}.old"  # where atomic_folder parks the previous one mid-swap
        hint = f" (the previous resume point is at {old}: rename it to {folder})" if old.is_dir() else ""
        raise FileNotFoundError(f"resume=True but {folder / TRAINING_STATE_FILE} does not exist{hint}")
    saved_config = read_config(folder)["model_config"]
    if saved_config != unwrap_model(model).config.to_dict():
        raise ValueError(f"{folder} was trained with another model config: {saved_config}")
    load_weights(folder, model)
    state = load_training_state(folder / TRAINING_STATE_FILE, optimizer, scheduler)
    saved_order = state.extra.get("sample_order")
    if saved_order != sample_order:
        raise ValueError(
            f"{folder}: resuming needs the same dataset size, batch_size and seed to replay the sample order; "
            f"saved {saved_order}, now {sample_order}"
        )
    return state


def _first_batch(dataset: Dataset, sampler: ShardedBatchSampler, epoch: int) -> dict[str, Any]:
    """This rank's first batch of `epoch`, read straight from the dataset (no loader iterator is made)."""
    if hasattr(dataset, "set_epoch"):
        dataset.set_epoch(epoch)
    sampler.set_epoch(epoch)
    indices = next(iter(sampler))
    return default_collate([dataset[i] for i in indices])


def _to_device(batch: dict[str, Any], device: torch.device) -> dict[str, Any]:
    return {k: v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}


def _batch_len(batch: dict[str, Any]) -> int:
    return next(v.shape[0] for v in batch.values() if isinstance(v, torch.Tensor))


def _finite_or_none(metrics: dict[str, float]) -> dict[str, float | None]:
    return {k: (v if math.isfinite(v) else None) for k, v in metrics.items()}


class _Loop:
    def __init__(
        self,
        cfg: TrainConfig,
        env: DistEnv,
        device: torch.device,
        wrapped: nn.Module,
        train_set: Dataset,
        valid_set: Dataset | None,
        sampler: ShardedBatchSampler,
        optimizer: torch.optim.Optimizer,
        scheduler: torch.optim.lr_scheduler.LRScheduler,
        total_steps: int,
        precision: str,
    ) -> None:
        self.cfg, self.env, self.device = cfg, env, device
        self.wrapped, self.model = wrapped, unwrap_model(wrapped)
        self.train_set, self.valid_set = train_set, valid_set
        self.optimizer, self.scheduler = optimizer, scheduler
        self.total, self.precision = total_steps, precision
        self.out_dir = Path(cfg.out_dir)
        self.steps_per_epoch = sampler.num_batches
        self.n_epochs = -(-total_steps // self.steps_per_epoch)
        self.params = [p for p in self.model.parameters() if p.requires_grad]
        self.extra: dict[str, Any] = {}  # the caller's checkpoint_extra
        self.validate: Validator | None = None  # the caller's, instead of a validation set
        self.sample_order: dict[str, int] = {}  # what a resume must match to replay the order

        # Own generators: a DataLoader without one draws its worker base seed from torch's
        # global RNG each time an iterator is made, which would shift dropout after a resume.
        self.sampler = sampler
        self.loader_rng = torch.Generator()
        self.loader = DataLoader(
            train_set,
            batch_sampler=sampler,
            num_workers=cfg.num_workers,
            pin_memory=device.type == "cuda",
            generator=self.loader_rng,
        )
        self.valid_loader = None
        if valid_set is not None:
            valid_sampler = ShardedBatchSampler(
                len(valid_set),
                cfg.batch_size,
                rank=env.rank,
                world_size=env.world_size,
                shuffle=False,
                drop_last=False,
            )
            self.valid_loader = DataLoader(
                valid_set,
                batch_sampler=valid_sampler,
                num_workers=cfg.num_workers,
                pin_memory=device.type == "cuda",
                generator=torch.Generator().manual_seed(cfg.seed),
            )

        self.history: list[dict[str, Any]] = []
        self.last_train: dict[str, Any] = {}
        self.last_valid: dict[str, Any] = {}
        self.in_update = False  # True while optimizer/scheduler state is half-updated
        self.interrupts = StepBoundaryInterrupts()

    # ------------------------------------------------------------------ main loop

    def run(self, state: TrainingState, resume: bool, on_step: StepCallback | None) -> TrainResult:
        self.step, self.best = state.step, state.best_metric
        # early stopping: the last loss that improved by min_delta, validations since, and whether it stopped
        stop = state.extra.get("early_stop", {}) if resume else {}
        self.reference, self.stale, self.stopped = (
            stop.get("reference"),
            stop.get("stale", 0),
            stop.get("stopped", False),
        )
        self.on_step = on_step
        self.loggers = None
        if self.env.is_main:
            entries = state.extra.get("metrics_entries") if resume else None
            self.loggers = MetricLoggers(self.cfg, self.out_dir, state.step if resume else None, entries)
        self.entries_at_point = self._entries()
        self.pbar = tqdm(
            total=self.total,
            initial=self.step,
            unit="step",
            desc="train",
            dynamic_ncols=True,
            disable=not (self.env.is_main and self.cfg.progress),
        )
        if resume and len(state.rng_states) == self.env.world_size:
            restore_rng_states(state.rng_states[self.env.rank])
        else:
            if resume:
                logger.warning(
                    "resumed with %d processes instead of %d: same sample order, different dropout masks",
                    self.env.world_size,
                    len(state.rng_states),
                )
            seed_everything(self.cfg.seed + self.env.rank + (1_000_003 * self.step if resume else 0))
        self.point = _Point(state.step, state.epoch, state.batch_in_epoch, capture_rng_states())
        if self.env.is_main:
            logger.info(
                "training %s for %d steps (%d per epoch), global batch %d over %d process(es), %s on %s",
                type(self.model).__name__,
                self.total,
                self.steps_per_epoch,
                self.cfg.batch_size,
                self.env.world_size,
                self.precision,
                self.device,
            )
        self.wrapped.train()
        self._reset_window()
        try:
            with self.interrupts:  # each step's update completes before a Ctrl-C is handled
                for epoch in range(state.epoch, self.n_epochs):
                    if self.step >= self.total or self.stopped:
                        break
                    start = state.batch_in_epoch if epoch == state.epoch else 0
                    end = self._train_epoch(epoch, start)
                    self._end_epoch(epoch, end)
        except KeyboardInterrupt:
            self._save_on_interrupt()
            raise
        finally:
            self.pbar.close()
            if self.loggers is not None:
                self.loggers.close()
        distributed.barrier(self.env)  # no rank returns before rank 0 has written the checkpoints
        return self._result()

    def _train_epoch(self, epoch: int, start: int) -> int:
        """Run this epoch's batches from `start`; returns the index of the next batch."""
        for ds in (self.train_set, self.valid_set):
            if hasattr(ds, "set_epoch"):
                ds.set_epoch(epoch)
        n = min(self.steps_per_epoch - start, self.total - self.step)
        if n <= 0:
            return start
        self.sampler.set_epoch(epoch, start)
        self.loader_rng.manual_seed(self.cfg.seed * 1_000_003 + epoch)  # worker seeds: a function of the epoch
        # Closed on the way out: an exception's traceback would otherwise keep the reading thread alive.
        # The loader's iterator (its worker processes, if any) is made here, on the main thread; the prefetch
        # thread only draws from it.
        with closing(prefetched(islice(iter(self.loader), n), prefetch_depth())) as batches:
            for b, batch in enumerate(batches, start=start):
                self._train_step(batch, epoch, b)
        return start + n

    def _train_step(self, batch: dict[str, Any], epoch: int, b: int) -> None:
        batch = _to_device(batch, self.device)
        self.optimizer.zero_grad(set_to_none=True)
        with autocast(self.precision, self.device):
            loss, metrics = self.wrapped(batch)
        loss.backward()
        # Same norm on every rank (DDP has averaged the gradients), so all ranks agree on a raise.
        grad_norm = torch.nn.utils.clip_grad_norm_(self.params, self.cfg.grad_clip or math.inf).item()
        if not math.isfinite(grad_norm):
            raise FloatingPointError(f"non-finite gradient norm at step {self.step + 1} (loss {loss.item()})")

        with self.interrupts.held():  # a Ctrl-C waits for the step to be complete: the resume point is this step
            self.in_update = True
            self.optimizer.step()
            self.scheduler.step()
            self.step += 1
            self.point = _Point(self.step, epoch, b + 1, capture_rng_states())
            self.in_update = False

            values = {"loss": loss.item(), **{k: float(v) for k, v in metrics.items()}, "grad_norm": grad_norm}
            for k, v in values.items():
                self.window[k] = self.window.get(k, 0.0) + v
            self.window_steps += 1
            self.pbar.update(1)
            self.pbar.set_postfix(loss=f"{values['loss']:.4g}", samples_s=f"{self._samples_per_s():.0f}", refresh=False)
            if self.step % self.cfg.log_every == 0 or self.step == self.total:
                self._log_train(epoch)
            self.entries_at_point = self._entries()  # this step's log belongs before the point: it is not replayed
        every = self.cfg.save_every_steps
        if every and self.step % every == 0 and b + 1 < self.steps_per_epoch and self.step < self.total:
            self._save_resume()  # epoch ends and the last step save anyway
        if self.on_step is not None:
            self.on_step(self.step, values)

    def _end_epoch(self, epoch: int, end: int) -> None:
        """Validate when due, save best/last, and move the resume point past this epoch."""
        finished = end == self.steps_per_epoch
        due = (epoch + 1) % self.cfg.eval_every_epochs == 0 or self.step >= self.total
        if (self.valid_loader is not None or self.validate is not None) and due:
            metrics = self._validate() if self.valid_loader is not None else self._validate_checkpoint(epoch)
            entry = {"step": self.step, "epoch": epoch, **{f"valid/{k}": v for k, v in metrics.items()}}
            self._record(entry)
            self.last_valid = entry
            loss = self._selection_metric(metrics)
            improved = loss is not None and math.isfinite(loss) and (self.best is None or loss < self.best)
            self._update_early_stop(loss, epoch)
            if improved:
                if self.env.is_main:
                    save_checkpoint(self.out_dir / BEST_DIR, self.model, self._checkpoint_extra(epoch))
                self.best = loss  # only once saved: an interrupted save must be redone on resume
        if self.env.is_main:
            save_checkpoint(self.out_dir / LAST_DIR, self.model, self._checkpoint_extra(epoch))
            if finished and epoch + 1 in self.cfg.snapshot_epochs:
                save_checkpoint(self.out_dir / snapshot_dir(epoch + 1), self.model, self._checkpoint_extra(epoch))
        next_epoch, next_batch = (epoch + 1, 0) if finished else (epoch, end)
        self.point = _Point(self.step, next_epoch, next_batch, capture_rng_states())
        self.entries_at_point = self._entries()  # now including this validation, which is not replayed
        self._save_resume()

    def _update_early_stop(self, loss: float | None, epoch: int) -> None:
        """Count validations without a min_delta improvement; stop after early_stop_patience of them."""
        if loss is None or not math.isfinite(loss):
            self.stale += 1
        elif self.reference is None or loss < self.reference * (1.0 - self.cfg.early_stop_min_delta):
            self.reference, self.stale = loss, 0
        else:
            self.stale += 1
        patience = self.cfg.early_stop_patience
        if patience is not None and self.stale >= patience and self.step < self.total:
            self.stopped = True
            entry = {"step": self.step, "epoch": epoch, "early_stop": 1.0}
            self._record(entry if self.best is None else {**entry, f"best/{self.cfg.select_on}": self.best})
            if self.env.is_main:
                logger.info(
                    "early stop after epoch %d: %d validations without a %.0f%% improvement; best %s %.4g",
                    epoch + 1,
                    patience,
                    100 * self.cfg.early_stop_min_delta,
                    self.cfg.select_on,
                    self.best if self.best is not None else math.nan,
                )

    def _selection_metric(self, metrics: dict[str, float]) -> float | None:
        """The validation metric best/ and early stopping go by (cfg.select_on)."""
        name = self.cfg.select_on
        if name != "loss" and name not in metrics:
            raise ValueError(f"select_on={name!r} is not among the validation metrics {sorted(metrics)}")
        return metrics.get(name)

    def _validate_checkpoint(self, epoch: int) -> dict[str, float]:
        """The caller's validation of this epoch's weights, saved as last/ for it to load (e.g. a policy's
        held-out action error, computed by the code that evaluates it), isolated from the training RNGs."""
        save_checkpoint(self.out_dir / LAST_DIR, self.model, self._checkpoint_extra(epoch))
        with preserved_global_state():
            metrics = dict(self.validate(self.out_dir / LAST_DIR))
        if "loss" not in metrics:
            raise ValueError(f"the validation of {self.out_dir / LAST_DIR} returned no 'loss': {sorted(metrics)}")
        return metrics

    @torch.no_grad()
    def _validate(self) -> dict[str, float]:
        """Means over the whole validation set (all ranks), weighted by batch size."""
        self.model.eval()  # the bare model: no DDP collectives, ranks may hold unequal shares
        sums: dict[str, float] = {}
        count = 0
        for batch in self.valid_loader:
            n = _batch_len(batch)
            with autocast(self.precision, self.device):
                loss, metrics = self.model(_to_device(batch, self.device))
            for k, v in {"loss": loss.item(), **{k: float(v) for k, v in metrics.items()}}.items():
                sums[k] = sums.get(k, 0.0) + v * n
            count += n
        self.wrapped.train()
        return distributed.weighted_means(sums, count, self.env)

    # ------------------------------------------------------------------ logging

    def _reset_window(self) -> None:
        self.window: dict[str, float] = {}
        self.window_steps = 0
        self.window_start = time.perf_counter()

    def _samples_per_s(self) -> float:
        elapsed = time.perf_counter() - self.window_start
        return self.window_steps * self.cfg.batch_size / elapsed if elapsed > 0 else 0.0

    def _log_train(self, epoch: int) -> None:
        means = distributed.weighted_means(self.window, self.window_steps, self.env)  # collective
        entry = {"step": self.step, "epoch": epoch, **{f"train/{k}": v for k, v in means.items()}}
        entry["train/lr"] = self.optimizer.param_groups[0]["lr"]
        entry["train/samples_per_s"] = self._samples_per_s()
        self._record(entry)
        self.last_train = entry
        self._reset_window()

    def _entries(self) -> int:
        """How many entries metrics.jsonl holds (rank 0; the others write none)."""
        return self.loggers.entries if self.loggers is not None else 0

    def _record(self, entry: dict[str, Any]) -> None:
        self.history.append(entry)
        if self.loggers is not None:
            self.loggers.log(entry)

    # ------------------------------------------------------------------ saving

    def _checkpoint_extra(self, epoch: int) -> dict[str, Any]:
        valid = {k.removeprefix("valid/"): v for k, v in self.last_valid.items() if k.startswith("valid/")}
        record = {
            "config": self.cfg.to_dict(),
            "step": self.step,
            "epoch": epoch,
            "precision": self.precision,
            "device": self.device.type,  # where it trained: no fingerprint holds it (ANYTRAJ_TRAINING_DEVICE)
            "stopped_early": self.stopped,
            "world_size": self.env.world_size,
            "valid_metrics": _finite_or_none(valid),
        }
        return {**self.extra, "training": record}

    def _save_resume(self) -> None:
        """Write out_dir/resume for self.point (collective: gathers every rank's RNG states)."""
        rng_states = distributed.gather_objects(self.point.rng, self.env)
        if not self.env.is_main:
            return
        p = self.point
        with atomic_folder(self.out_dir / RESUME_DIR) as tmp:
            write_checkpoint_files(tmp, self.model, self._checkpoint_extra(p.epoch))
            save_training_state(
                tmp / TRAINING_STATE_FILE,
                self.optimizer,
                self.scheduler,
                p.step,
                p.epoch,
                p.batch_in_epoch,
                rng_states,
                self.best,
                # metrics_entries: what metrics.jsonl holds up to this point; a resume cuts it back to that
                extra={
                    "precision": self.precision,
                    "sample_order": self.sample_order,
                    "metrics_entries": self.entries_at_point,
                    "early_stop": {"reference": self.reference, "stale": self.stale, "stopped": self.stopped},
                },
            )

    def _save_on_interrupt(self) -> None:
        if self.in_update:
            logger.warning("interrupted inside the optimizer update: kept the previous resume point")
        elif self.env.is_distributed:
            # Saving needs every rank's RNG state, and the other ranks may not be here.
            logger.warning("interrupted: distributed runs resume from the last periodic/epoch-end save")
        else:
            self._save_resume()
            logger.warning("interrupted: saved the resume point at step %d to %s", self.point.step, self.out_dir)

    def _result(self) -> TrainResult:
        final = {k: v for k, v in {**self.last_train, **self.last_valid}.items() if k not in ("step", "epoch")}
        return TrainResult(
            best_path=self.out_dir / BEST_DIR if self.best is not None else None,
            last_path=self.out_dir / LAST_DIR,
            resume_path=self.out_dir / RESUME_DIR,
            final_metrics=final,
            history=self.history,
            step=self.step,
            precision=self.precision,
            best_metric=self.best,
            stopped_early=self.stopped,
            epochs=self.step / self.steps_per_epoch,
        )
