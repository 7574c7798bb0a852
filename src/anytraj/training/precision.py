"""Choosing fp32 or bf16 autocast, and the autocast context itself.

On this project's CPUs bf16 matmuls run ~5x faster (AMX), but small models are dominated by
element-wise ops and autocast's casts, where bf16 can be slower. So "auto" on CPU times a
forward+backward of a real training batch in each precision (after a tiny warm-up pass, the
fastest of TIMED_REPEATS interleaved passes) and keeps bf16 only when it is clearly faster:
bf16 costs precision, so a gain inside timing noise is not worth it. A CPU without native bf16
(no AMX / AVX-512 BF16) gets fp32 without timing: bf16 is emulated there, ~10x slower.

"auto" is for interactive use: what it picks depends on the machine and its load. A comparison pins
its precision instead (`pinned_precision`, which the benchmark wraps its run in), so that every CPU
kind computes the same kind of result; `ANYTRAJ_TRAINING_PRECISION` and `ANYTRAJ_INFERENCE_PRECISION`
force training's "auto" and inference's choice by hand.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import math
import os
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
from torch import nn

from anytraj.training.distributed import DistEnv
from anytraj.training.rng import capture_rng_states, restore_rng_states

logger = logging.getLogger(__name__)

# bf16 must take at most this fraction of the fp32 time to be chosen.
BF16_MAX_TIME_RATIO = 0.9
# Samples of the untimed warm-up pass per precision: it pays the one-time costs (library init,
# kernel selection) at a fraction of a step.
WARMUP_SAMPLES = 4
# Timed full-batch passes per precision, interleaved; the fastest counts, so a burst of load
# from other processes during one pass does not decide.
TIMED_REPEATS = 2
FIXED_PRECISIONS = ("fp32", "bf16")
TRAINING_ENV = "ANYTRAJ_TRAINING_PRECISION"
INFERENCE_ENV = "ANYTRAJ_INFERENCE_PRECISION"


def autocast(precision: str, device: torch.device) -> contextlib.AbstractContextManager:
    if precision == "bf16":
        return torch.autocast(device_type=device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


def _forward_backward(model: nn.Module, batch: dict[str, Any], precision: str, device: torch.device) -> float:
    start = time.perf_counter()
    with autocast(precision, device):
        loss, _ = model(batch)
    loss.backward()
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    seconds = time.perf_counter() - start
    for p in model.parameters():
        p.grad = None
    return seconds


def measure_step_times(model: nn.Module, batch: dict[str, Any], device: torch.device) -> dict[str, float]:
    """{"fp32": s, "bf16": s} for `model` (unwrapped, on device) on `batch`, without side effects.

    Costs about 2 * TIMED_REPEATS training steps at startup.
    """
    rng = capture_rng_states()
    buffers = [b.detach().clone() for b in model.buffers()]
    was_training = model.training
    model.train()
    precisions = ("fp32", "bf16")
    try:
        few = {k: v[:WARMUP_SAMPLES] if isinstance(v, torch.Tensor) else v for k, v in batch.items()}
        for p in precisions:
            _forward_backward(model, few, p, device)
        times = {p: math.inf for p in precisions}
        for _ in range(TIMED_REPEATS):
            for p in precisions:
                times[p] = min(times[p], _forward_backward(model, batch, p, device))
        return times
    finally:
        with torch.no_grad():
            for b, saved in zip(model.buffers(), buffers, strict=True):
                b.copy_(saved)
        model.train(was_training)
        restore_rng_states(rng)


def resolve_precision(
    requested: str, model: nn.Module, batch: dict[str, Any] | None, device: torch.device, env: DistEnv
) -> str:
    """The precision to train with: "fp32" or "bf16". Every rank returns the same choice. "auto" takes
    `ANYTRAJ_TRAINING_PRECISION` when it is set (as inside `pinned_precision`)."""
    if requested != "auto":
        return requested
    forced = _forced(TRAINING_ENV)
    if forced is not None:
        return forced
    if device.type == "cuda":
        return "bf16" if torch.cuda.is_bf16_supported() else "fp32"
    if device.type != "cpu" or batch is None:
        return "fp32"
    if not cpu_has_native_bf16():  # emulated bf16 is ~10x slower: timing it would cost minutes to lose
        if env.is_main:
            logger.info("precision auto -> fp32 (this CPU has no native bf16)")
        return "fp32"
    times = measure_step_times(model, batch, device)
    if env.is_distributed:
        # Sum the ranks' timings so they cannot pick differently.
        t = torch.tensor([times["fp32"], times["bf16"]], dtype=torch.float64)
        dist.all_reduce(t)
        times = {"fp32": t[0].item(), "bf16": t[1].item()}
    choice = "bf16" if times["bf16"] <= BF16_MAX_TIME_RATIO * times["fp32"] else "fp32"
    if env.is_main:
        logger.info(
            "precision auto -> %s (one forward+backward: fp32 %.1f ms, bf16 %.1f ms)",
            choice,
            1000 * times["fp32"],
            1000 * times["bf16"],
        )
    return choice


@functools.cache
def cpu_has_native_bf16() -> bool:
    """Whether this CPU computes bf16 matmuls in hardware (AMX or AVX-512 BF16). Without it (measured on an
    AMD EPYC without AVX-512: a 3136 x 128 x 512 Linear took 52 ms in bf16 autocast vs 5 ms in fp32) bf16 is
    emulated and ~10x slower than fp32."""
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return any(flag in flags.split() for flag in ("amx_bf16", "avx512_bf16"))


def inference_precision() -> str:
    """ "bf16" or "fp32" for CPU inference (policies in closed loop, the frozen track transformer's
    predictions): bf16 where the CPU has it natively, else fp32. `ANYTRAJ_INFERENCE_PRECISION` overrides."""
    forced = _forced(INFERENCE_ENV)
    if forced is not None:
        return forced
    return "bf16" if cpu_has_native_bf16() else "fp32"


def _forced(variable: str) -> str | None:
    forced = os.environ.get(variable)
    if forced is not None and forced not in FIXED_PRECISIONS:
        raise ValueError(f"{variable} must be one of {FIXED_PRECISIONS}, got {forced!r}")
    return forced


@contextlib.contextmanager
def pinned_precision(precision: str) -> Iterator[None]:
    """Training ("auto") and inference both at `precision` inside the block, in this process and in the
    worker processes it starts (they inherit the environment); the previous values come back after."""
    if precision not in FIXED_PRECISIONS:
        raise ValueError(f"precision must be one of {FIXED_PRECISIONS}, got {precision!r}")
    saved = {name: os.environ.get(name) for name in (TRAINING_ENV, INFERENCE_ENV)}
    os.environ.update(dict.fromkeys(saved, precision))
    try:
        yield
    finally:
        for name, value in saved.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value


def inference_autocast() -> contextlib.AbstractContextManager:
    """CPU autocast at `inference_precision()`."""
    return torch.autocast("cpu", dtype=torch.bfloat16, enabled=inference_precision() == "bf16")
