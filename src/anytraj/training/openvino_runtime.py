"""Inference on OpenVINO, opt-in: `ANYTRAJ_INFERENCE_RUNTIME=openvino`.

Where it applies: the track transformer's predictions (`predict_grid_tracks`: ATM's and ATM-DP's steps, their
track caches) and the ATM / BC policy's step (`ATMPolicy.select_action`: the newest frame's encoding and the
action decoding). Measured on an AVX-512 bf16 CPU (docs/benchmarks/bf16_paths.md, policy.md): the paper track
transformer on two views takes 25-28 ms in OpenVINO bf16 (76-83 % of the bf16 matmul peak of the same rounds)
against 34-41 ms in torch's bf16 fast path, the same held-out track error; the small preset's policy step
0.7 ms against 2.5 ms.

Each function is exported once per process, weights and input shapes (torch.onnx's dynamo exporter, opset 18:
1-8 s each; the policy's decoder once per window length while the first episode fills its window), compiled
by OpenVINO for the CPU with the inference precision as its INFERENCE_PRECISION_HINT, and exported again when a
weight changes (an optimizer step, a load). Its fp32 is OpenVINO's, not torch's: the same outputs to ~1e-6,
not bit for bit, so the benchmark's protocol keeps the default runtime, "torch" (unset the variable, or set
it to "torch", to switch OpenVINO off).

Fork safety: each compile used to make (and drop) its own OpenVINO Core; once the compiled models and their
Cores were gone, the next fork (a DataLoader worker) segfaulted the parent. One Core is now kept for the life of
the process (`openvino_core`), and training with DataLoader workers after OpenVINO ran is tested
(tests/test_openvino_runtime.py, whose cases still run in a process of their own so that a native crash fails
one test, not the suite).
"""

from __future__ import annotations

import os
import tempfile
import weakref
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import nn

if TYPE_CHECKING:  # imported only where OpenVINO is asked for
    import openvino

RUNTIME_ENV = "ANYTRAJ_INFERENCE_RUNTIME"
RUNTIMES = ("torch", "openvino")
_HINTS = {"fp32": "f32", "bf16": "bf16"}
# module -> {(name, weights stamp, input shapes, precision): compiled model}; beside the module rather than on
# it, since the exporter puts the module's attributes back as they were before it ran
_COMPILED: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def inference_runtime() -> str:
    """`ANYTRAJ_INFERENCE_RUNTIME`, "torch" when unset."""
    runtime = os.environ.get(RUNTIME_ENV, "torch")
    if runtime not in RUNTIMES:
        raise ValueError(f"{RUNTIME_ENV} must be one of {RUNTIMES}, got {runtime!r}")
    return runtime


class _Function(nn.Module):
    """fn(*tensors) as a forward, with the module whose weights it reads, for the exporter."""

    def __init__(self, module: nn.Module, fn: Callable[..., torch.Tensor]) -> None:
        super().__init__()
        self.module = module
        self.fn = fn

    def forward(self, *tensors: torch.Tensor) -> torch.Tensor:
        return self.fn(*tensors)


def openvino_function(
    module: nn.Module, name: str, fn: Callable[..., torch.Tensor], precision: str
) -> Callable[..., torch.Tensor]:
    """`fn(*tensors) -> tensor`, a function of `module`'s weights (e.g. its `predict`), run by OpenVINO in
    `precision` ("fp32" or "bf16"); `name` tells apart the functions of one module. Returns float32."""
    if precision not in _HINTS:
        raise ValueError(f"precision must be one of {tuple(_HINTS)}, got {precision!r}")

    def run(*tensors: torch.Tensor) -> torch.Tensor:
        compiled = _compiled(module, name, fn, tensors, precision)
        out = compiled([t.detach().float().numpy() for t in tensors])[0]
        return torch.from_numpy(np.asarray(out, dtype=np.float32))

    return run


_made = {"exports": 0}  # exports made in this process (tests check that a call reuses one)


_CORE: list = []  # the process's one OpenVINO Core, never released (see `openvino_core`)


def openvino_core() -> openvino.Core:
    """OpenVINO's Core, made once and kept for the life of the process: with a Core per compile, dropping the
    compiled models and their Cores (a policy collected, a stale export replaced) and then forking (a DataLoader
    worker) segfaulted the parent, reproducibly (the native cause is not traced; a Core kept alive ends it)."""
    import openvino as ov

    if not _CORE:
        _CORE.append(ov.Core())
    return _CORE[0]


def exports(module: nn.Module | None = None) -> int:
    """How many compiled exports of `module`'s functions are kept (those of its current weights); without a
    module, how many exports this process has made."""
    return _made["exports"] if module is None else len(_COMPILED.get(module, {}))


def _stamp(module: nn.Module) -> tuple:
    """Changes whenever a weight does: every parameter's version counter and storage."""
    return tuple((p._version, p.data_ptr()) for p in module.parameters())


def _compiled(module: nn.Module, name: str, fn, tensors: tuple[torch.Tensor, ...], precision: str):

    cache = _COMPILED.setdefault(module, {})
    stamp = _stamp(module)
    for key in [k for k in cache if k[1] != stamp]:  # weights changed: the old exports are stale
        del cache[key]
    shapes = tuple(tuple(t.shape) for t in tensors)
    if (name, stamp, shapes, precision) not in cache:
        was_training = module.training
        module.eval()
        try:
            with tempfile.TemporaryDirectory() as folder, torch.inference_mode(False), torch.no_grad():
                path = Path(folder) / f"{name}.onnx"
                example = tuple(t.detach().float().clone() for t in tensors)
                torch.onnx.export(_Function(module, fn), example, str(path), dynamo=True, opset_version=18,
                                  verbose=False)  # fmt: skip
                config = {
                    "INFERENCE_PRECISION_HINT": _HINTS[precision],
                    "INFERENCE_NUM_THREADS": torch.get_num_threads(),
                }
                core = openvino_core()
                compiled = core.compile_model(core.read_model(str(path)), "CPU", config)
        finally:
            module.train(was_training)
        _made["exports"] += 1
        stamp = _stamp(module)  # should the exporter touch a weight's version counter, the stamp after it counts
        cache[name, stamp, shapes, precision] = compiled
    return cache[name, stamp, shapes, precision]
