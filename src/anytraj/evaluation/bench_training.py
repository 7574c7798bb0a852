"""`anytraj bench training`: where a training step's time goes, for the `small` ATM, BC and track transformer.

Each model is built as its training command builds it (`prepare_policy_training`,
`prepare_track_training`) on a real dataset, then timed three ways at batch B:
- data: the DataLoader alone (window reading, augmentation, collation), as training loads it;
- compute: forward + backward + gradient clipping + AdamW on one fixed batch (no loading);
- training: the real loop (`train`) for a few steps, timed step to step after a warm-up, twice: with
  loading inline on the main thread (ANYTRAJ_PREFETCH=0, as before the prefetch thread) and with
  the loop's default prefetch thread (`training/prefetch.py`): the before and after of one run.
FLOPs per sample (matmuls and convolutions of forward + backward, as torch counts them) against the
matmul peak measured in the same run give the model FLOP utilisation (MFU). When training is far
below compute, loading is what to move off the main thread; when compute is far below the peak,
the kernels are.
"""

from __future__ import annotations

import math
import os
import platform
import tempfile
import time
from datetime import date
from pathlib import Path
from typing import Any

import torch
from torch.utils.data import DataLoader
from torch.utils.flop_counter import FlopCounterMode

from anytraj.models.bench import cpu_description, matmul_peak, write_cpu_section
from anytraj.training.distributed import pinned_environ
from anytraj.training.rng import preserved_global_state

TRACK_MODEL = "track_transformer"  # the model name that times the track transformer itself
POLICY_BATCH = 32  # the benchmark's policy_batch_size; the track transformer's is TRACK_TRAIN_DEFAULTS'


def benchable_models() -> tuple[str, ...]:
    """What `--models` takes: the track transformer, and every registered policy that needs no upstream stage
    but the track transformer (a 1-step one is trained for those that need it: their weights do not matter)."""
    from anytraj.policies import available_policies, policy_needs

    policies = [p for p in available_policies() if set(policy_needs(p, "small").upstream) <= {TRACK_MODEL}]
    return (*policies, TRACK_MODEL)


def default_models() -> tuple[str, ...]:
    """The benchmark's default comparison (ATM and BC) and the track transformer."""
    from anytraj.policies.ablations import experiment_methods

    return (*experiment_methods("comparison").methods, TRACK_MODEL)


def bench_dataset(root: Path, progress: bool = True) -> Path:
    """A small Meta-World dataset with exact sim tracks (made once under `root`, then reused): 2 tasks x 6
    episodes at 128 px, every episode labeled. Deterministic: the same files on every machine of one kind."""
    from anytraj.envs.collect import CollectConfig, collect
    from anytraj.tracking.annotate import AnnotateConfig, annotate

    out = root / "bench_training.h5"
    if not out.exists():
        cfg = CollectConfig(
            tasks=["reach", "button-press-topdown"], episodes_per_task=6, labeled_per_task=6, image_size=128, seed=0
        )
        collect(out, cfg, workers=1, progress=progress)
    if not out.with_suffix(".tracks.h5").exists():
        annotate(out, AnnotateConfig(), progress=progress)
    return out


@preserved_global_state()
def bench_training(
    dataset: Path, models: tuple[str, ...] = (), steps: int = 8, num_workers: int = 0, precision: str = "fp32"
) -> dict[str, Any]:
    """One row per model (`benchable_models()`; default `default_models()`): FLOPs per sample, samples/s of data,
    compute and training, MFU."""
    from anytraj.models.training_track_transformer import (
        TRACK_TRAIN_DEFAULTS,
        prepare_track_training,
        track_train_config,
        train_track_transformer,
    )
    from anytraj.policies import policy_needs
    from anytraj.policies.factory import prepare_policy_training
    from anytraj.training.config import TrainConfig

    models = models or default_models()
    unknown = sorted(set(models) - set(benchable_models()))
    if unknown:
        raise ValueError(f"bench training: cannot time {unknown}; it times {', '.join(benchable_models())}")
    batch = {name: TRACK_TRAIN_DEFAULTS["batch_size"] if name == TRACK_MODEL else POLICY_BATCH for name in models}
    with_tracks = {m for m in models if m != TRACK_MODEL and TRACK_MODEL in policy_needs(m, "small").upstream}

    peaks = {"fp32": matmul_peak(torch.float32)}
    if precision == "bf16":
        peaks["bf16"] = matmul_peak(torch.bfloat16)
    rows = []
    with tempfile.TemporaryDirectory(prefix="anytraj-bench-training-") as tmp:
        root = Path(tmp)

        def config(name: str, **values: Any) -> TrainConfig:
            return TrainConfig(
                out_dir=str(root / name),
                max_steps=steps + 2,
                batch_size=batch[name],
                lr=1e-4,
                warmup_steps=1,
                precision=precision,
                progress=False,
                tensorboard=False,
                log_every=10**6,
                num_workers=num_workers,
                seed=0,
                **values,
            )

        upstream: dict[str, Path] = {}
        if with_tracks:  # ATM trains on a track transformer's predictions: a 1-step one (weights do not matter)
            tt_cfg = track_train_config(
                root / "tt_upstream", max_steps=1, batch_size=8, progress=False, tensorboard=False, precision="fp32"
            )
            upstream[TRACK_MODEL] = train_track_transformer(dataset, tt_cfg).last_path
        for name in models:
            cfg = config(name)
            if name == TRACK_MODEL:
                model, train_set, _, _ = prepare_track_training(dataset, cfg)
            else:
                needs = upstream if name in with_tracks else {}
                model, train_set, _, _ = prepare_policy_training(name, dataset, cfg, needs, labeled_per_task=None)
            rows.append(
                {
                    "model": name,
                    "batch_size": cfg.batch_size,
                    "train_samples": len(train_set),
                    **_time_model(model, train_set, cfg, steps),
                }
            )
    for row in rows:
        for what in ("compute", "training"):
            row[f"mfu_{what}"] = row["flops_per_sample"] * row[f"{what}_samples_per_s"] / peaks[precision]
    return {
        "rows": rows,
        "peaks": peaks,
        "precision": precision,
        "steps": steps,
        "num_workers": num_workers,
        "threads": torch.get_num_threads(),
        "dataset": str(dataset),
    }


def _time_model(model: torch.nn.Module, train_set, cfg, steps: int) -> dict[str, float]:
    from anytraj.training.loop import train
    from anytraj.training.optim import make_optimizer
    from anytraj.training.precision import autocast
    from anytraj.training.prefetch import prefetch_depth

    B, cpu = cfg.batch_size, torch.device("cpu")
    loader = DataLoader(
        train_set,
        batch_size=B,
        shuffle=True,
        num_workers=cfg.num_workers,
        drop_last=True,
        generator=torch.Generator().manual_seed(0),
    )
    batches = iter(loader)
    batch = next(batches)  # warm-up (file handles, worker start)
    start = time.perf_counter()
    for _ in range(steps):
        next(batches)
    data_s = (time.perf_counter() - start) / steps

    initial = {k: v.detach().clone() for k, v in model.state_dict().items()}
    model.train()
    with FlopCounterMode(display=False) as counter:
        loss, _ = model(batch)
        loss.backward()
    flops = float(counter.get_total_flops())
    optimizer = make_optimizer(model, cfg)
    params = [p for p in model.parameters() if p.requires_grad]

    def step() -> None:
        optimizer.zero_grad(set_to_none=True)
        with autocast(cfg.precision, cpu):
            loss, _ = model(batch)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip or math.inf)
        optimizer.step()

    step()
    start = time.perf_counter()
    for _ in range(steps):
        step()
    compute_s = (time.perf_counter() - start) / steps

    loops = {}
    for name, depth in (("inline", "0"), ("prefetch", str(prefetch_depth()))):  # before / after the thread
        model.load_state_dict(initial)  # the loop trains from the weights it was built with
        stamps: list[float] = []
        with pinned_environ("ANYTRAJ_PREFETCH", depth):
            train(model, train_set, None, cfg, on_step=lambda *_, s=stamps: s.append(time.perf_counter()))
        loops[name] = B / ((stamps[-1] - stamps[1]) / (len(stamps) - 2))  # after two warm-up steps
    return {
        "flops_per_sample": flops / B,
        "data_samples_per_s": B / data_s,
        "compute_samples_per_s": B / compute_s,
        "inline_samples_per_s": loops["inline"],
        "training_samples_per_s": loops["prefetch"],
    }


def write_training_report(result: dict, out: Path, command: str) -> str:
    peaks = ", ".join(f"{p} {v / 1e9:.0f} GFLOP/s" for p, v in result["peaks"].items())
    lines = [
        f"Command: `{command}`  ",
        f"Date: {date.today().isoformat()}  ",
        f"Load average (1 min) when the report was written: {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores "
        "(other jobs on the machine slow these numbers).  ",
        f"Machine: {platform.machine()}, {cpu_description()}, {result['threads']} torch threads, torch "
        f"{torch.__version__}; precision {result['precision']}; DataLoader workers {result['num_workers']}",
        "",
        "The `small` presets, built as their training commands build them on a small real dataset "
        "(Meta-World, 2 tasks x 6 episodes at 128 px, exact sim tracks), timed three ways at their default batch: "
        "*data* = the DataLoader alone, *compute* = forward + backward + clipping + AdamW on one fixed batch, "
        f"*training* = the real loop, step to step ({result['steps']} steps after 2 warm-up steps). "
        f"MFU = FLOPs per sample (forward + backward, torch's count) x samples/s / the matmul peak of this run "
        f"(2048x2048: {peaks}).",
        "",
        "| model | batch | training samples | GFLOP / sample | data (samples/s) | compute (samples/s) "
        "| training, inline loading (samples/s) | training, prefetch thread (samples/s) | speed-up "
        "| MFU compute | MFU training | loading's share of an inline step |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in result["rows"]:
        share = max(0.0, 1 - r["inline_samples_per_s"] / r["compute_samples_per_s"])
        lines.append(
            f"| {r['model']} | {r['batch_size']} | {r['train_samples']:,} | {r['flops_per_sample'] / 1e9:.3f} | "
            f"{r['data_samples_per_s']:.0f} | {r['compute_samples_per_s']:.0f} | {r['inline_samples_per_s']:.0f} | "
            f"{r['training_samples_per_s']:.0f} | {r['training_samples_per_s'] / r['inline_samples_per_s']:.2f}x | "
            f"{100 * r['mfu_compute']:.0f} % | {100 * r['mfu_training']:.0f} % | {100 * share:.0f} % |"
        )
    lines += [
        "",
        "Loading's share = 1 - inline training / compute: the part of a step the model waits for its batch "
        "when loading runs on the main thread. The prefetch thread (the default; ANYTRAJ_PREFETCH=0 turns it off) "
        "overlaps it with the step's kernels; on 2 cores it still takes CPU time from them, so the loop stays "
        "below compute alone. MFU training is the prefetch loop's.",
        "",
    ]
    return write_cpu_section(out, "Training throughput", "\n".join(lines))
