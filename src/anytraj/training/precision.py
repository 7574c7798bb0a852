"""Choosing fp32 or bf16 autocast, and the autocast context itself.

On this project's CPUs bf16 matmuls run ~5x faster (AMX), but small models are dominated by
element-wise ops and autocast's casts, where bf16 can be slower. So "auto" on CPU times a
forward+backward of a real training batch in each precision (after a tiny warm-up pass, the
fastest of TIMED_REPEATS interleaved passes) and keeps bf16 only when it is clearly faster:
bf16 costs precision, so a gain inside timing noise is not worth it. A CPU without native bf16
(no AMX / AVX-512 BF16) gets fp32 without timing: bf16 is emulated there, ~10x slower.

Inference is chosen the same way, per model (`measured_precision`): on a CPU with native bf16 the
first inference of a model is timed in both precisions and bf16 kept only when clearly faster (on an
AVX-512 EPYC the small Diffusion Policy is overhead-bound and 1.4x slower in bf16, ATM's step and the
paper presets 1.3-2x faster: docs/benchmarks/policy.md); the choice is cached on disk per CPU kind,
torch version and model, so a machine decides once.

"auto" is for interactive use: what it picks depends on the machine and its load. A comparison pins
its precision instead (`pinned_precision`, which the benchmark wraps its run in), so that every CPU
kind computes the same kind of result; `ANYTRAJ_TRAINING_PRECISION` and `ANYTRAJ_INFERENCE_PRECISION`
force training's "auto" and inference's choice by hand.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import logging
import math
import os
import time
from collections.abc import Callable, Iterator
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
# Where the measured inference choices are kept (a cache: deleting it only costs a re-measurement).
CACHE_ENV = "ANYTRAJ_CACHE_DIR"
INFERENCE_CACHE_FILE = "inference_precision.json"
# Timed inferences per precision, interleaved, after one untimed warm-up each; the fastest counts.
INFERENCE_TIMED_REPEATS = 3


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
    return bool({"amx_bf16", "avx512_bf16"} & cpu_info()[1])


@functools.cache
def cpu_info() -> tuple[str, frozenset[str]]:
    """(the CPU's model name, its instruction-set flags) from /proc/cpuinfo; ("", empty) where it is unreadable."""
    from anytraj.mkl_vendor import cpu_fields

    fields = cpu_fields()
    return fields.get("model name", ""), frozenset(fields.get("flags", "").split())


def inference_precision() -> str:
    """What inference runs in without a model to measure: the forced `ANYTRAJ_INFERENCE_PRECISION`, "fp32"
    on a CPU without native bf16, else "auto" (each model measured: `measured_precision`)."""
    forced = _forced(INFERENCE_ENV)
    if forced is not None:
        return forced
    return "auto" if cpu_has_native_bf16() else "fp32"


def forced_inference_precision() -> str | None:
    """`ANYTRAJ_INFERENCE_PRECISION` ("fp32" or "bf16") when set, else None."""
    return _forced(INFERENCE_ENV)


@functools.cache
def cpu_kind() -> str:
    """The CPU model and a digest of its instruction-set flags: "AMD EPYC" names CPUs with and without
    AVX-512, whose best precision differs."""
    model, flags = cpu_info()
    return f"{model or 'unknown CPU'} [{hashlib.sha1(' '.join(sorted(flags)).encode()).hexdigest()[:8]}]"


def model_key(*parts: Any) -> str:
    """A short stable digest of configs and shapes (anything JSON can print, dataclasses included)."""
    import dataclasses

    def plain(x: Any) -> Any:
        return dataclasses.asdict(x) if dataclasses.is_dataclass(x) and not isinstance(x, type) else str(x)

    text = json.dumps(parts, sort_keys=True, default=plain)
    return hashlib.sha1(text.encode()).hexdigest()[:16]


# (cache key) -> choice, for this process: a model measured once is not re-read from disk every step.
_CHOSEN: dict[str, str] = {}


def inference_cache_path() -> Path:
    return Path(os.environ.get(CACHE_ENV) or Path.home() / ".cache" / "anytraj") / INFERENCE_CACHE_FILE


def _read_cache(path: Path) -> dict[str, Any]:
    try:
        cached = json.loads(path.read_text())
    except (OSError, ValueError):  # absent or unreadable: a cache, so measure again
        return {}
    return cached if isinstance(cached, dict) else {}


def measured_precision(name: str, key: str, run: Callable[[str], Any]) -> str:
    """ "fp32" or "bf16" for inference of model `name` (configuration digest `key`): the forced precision,
    fp32 on a CPU without native bf16, else the faster of the two by timing `run(precision)` (one
    inference, without side effects, in that precision), bf16 only at <= BF16_MAX_TIME_RATIO of fp32.
    Measured once per CPU kind, torch version and model; kept in `inference_cache_path()`."""
    forced = _forced(INFERENCE_ENV)
    if forced is not None:
        return forced
    if not cpu_has_native_bf16():
        return "fp32"
    full_key = f"{cpu_kind()} | torch {torch.__version__} | {name} {key}"
    if full_key in _CHOSEN:
        return _CHOSEN[full_key]
    path = inference_cache_path()
    entry = _read_cache(path).get(full_key)
    if not (isinstance(entry, dict) and entry.get("choice") in FIXED_PRECISIONS):
        times = _time_inference(run)
        choice = "bf16" if times["bf16"] <= BF16_MAX_TIME_RATIO * times["fp32"] else "fp32"
        entry = {
            "choice": choice,
            "fp32_ms": round(1e3 * times["fp32"], 3),
            "bf16_ms": round(1e3 * times["bf16"], 3),
            "rule": f"bf16 only at <= {BF16_MAX_TIME_RATIO} x the fp32 time",
            "measured": time.strftime("%Y-%m-%d"),
        }
        from anytraj.atomic import write_json_atomic

        cached = _read_cache(path)  # again: another process may have added its models meanwhile
        cached[full_key] = entry
        try:
            write_json_atomic(path, cached)
        except OSError as error:  # a read-only home only costs a re-measurement next time
            logger.warning("could not keep the inference precision in %s: %s", path, error)
    logger.info(
        "inference precision of %s -> %s (one inference: fp32 %.1f ms, bf16 %.1f ms; %s)",
        name,
        entry["choice"],
        entry["fp32_ms"],
        entry["bf16_ms"],
        entry.get("rule", ""),
    )
    _CHOSEN[full_key] = entry["choice"]
    return entry["choice"]


def _time_inference(run: Callable[[str], Any]) -> dict[str, float]:
    rng = capture_rng_states()
    try:
        for p in FIXED_PRECISIONS:  # warm-up: library init and kernel selection
            run(p)
        times = {p: math.inf for p in FIXED_PRECISIONS}
        for _ in range(INFERENCE_TIMED_REPEATS):
            for p in FIXED_PRECISIONS:
                start = time.perf_counter()
                run(p)
                times[p] = min(times[p], time.perf_counter() - start)
        return times
    finally:
        restore_rng_states(rng)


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
