"""The track transformer's `predict` on OpenVINO, opt-in: `ANYTRAJ_TT_RUNTIME=openvino`.

Measured on an AVX-512 bf16 CPU (docs/benchmarks/bf16_paths.md): the paper preset on two views takes 25-28 ms
in OpenVINO bf16 (76-83 % of the bf16 matmul peak of the same rounds) against 36-41 ms in torch's bf16 fast
path, with the same held-out track error (-0.01 %). The model is exported once per process, weights and batch
size (torch.onnx's dynamo exporter, opset 18: 2-8 s), compiled by OpenVINO for the CPU with the precision as
its INFERENCE_PRECISION_HINT, and exported again when a weight changes (an optimizer step, a load). fp32 is
OpenVINO's fp32, not torch's: the same tracks to ~1e-6, not bit for bit, so the benchmark's protocol keeps the
default runtime ("torch"); unset the variable, or set it to "torch", to switch it off.
"""

from __future__ import annotations

import os
import tempfile
import weakref
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from torch import nn

RUNTIME_ENV = "ANYTRAJ_TT_RUNTIME"
RUNTIMES = ("torch", "openvino")
# model -> {(weights stamp, shapes, precision): compiled model}; beside the model rather than on it, since the
# exporter puts back the module's attributes as they were before it ran
_COMPILED: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
_HINTS = {"fp32": "f32", "bf16": "bf16"}


def tt_runtime() -> str:
    """The track transformer's inference runtime: `ANYTRAJ_TT_RUNTIME`, "torch" when unset."""
    runtime = os.environ.get(RUNTIME_ENV, "torch")
    if runtime not in RUNTIMES:
        raise ValueError(f"{RUNTIME_ENV} must be one of {RUNTIMES}, got {runtime!r}")
    return runtime


class _Predict(nn.Module):
    """`predict` as a forward, for the exporter."""

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.model = model

    def forward(self, image: torch.Tensor, text: torch.Tensor, query: torch.Tensor) -> torch.Tensor:
        return self.model.predict(image, text, query)


def openvino_predict(model: nn.Module, precision: str) -> Callable[..., torch.Tensor]:
    """`model.predict` run by OpenVINO in `precision` ("fp32" or "bf16"): image (B, C, S, S) in [0, 1], text
    (B, text_dim), query points (B, K, 2) -> tracks (B, K, H, 2) float32, as `predict` returns them."""
    if precision not in _HINTS:
        raise ValueError(f"precision must be one of {tuple(_HINTS)}, got {precision!r}")

    def run(image: torch.Tensor, text: torch.Tensor, query: torch.Tensor) -> torch.Tensor:
        compiled = _compiled(model, (image, text, query), precision)
        feed = {"image": image.float().numpy(), "text": text.float().numpy(), "query": query.float().numpy()}
        return torch.from_numpy(np.asarray(compiled(feed)[0], dtype=np.float32))

    return run


def exports(model: nn.Module) -> int:
    """How many compiled exports of `model` are kept (one per batch shape and precision of its current weights)."""
    return len(_COMPILED.get(model, {}))


def _stamp(model: nn.Module) -> tuple:
    """Changes whenever a weight does: every parameter's version counter and storage."""
    return tuple((p._version, p.data_ptr()) for p in model.parameters())


def _compiled(model: nn.Module, inputs: tuple[torch.Tensor, ...], precision: str):
    import openvino as ov

    cache = _COMPILED.setdefault(model, {})
    stamp = _stamp(model)
    for key in [k for k in cache if k[0] != stamp]:  # weights changed: the old exports are stale
        del cache[key]
    shapes = (tuple(inputs[0].shape), tuple(inputs[2].shape), precision)
    if (stamp, *shapes) not in cache:
        was_training = model.training
        model.eval()
        try:
            with tempfile.TemporaryDirectory() as folder, torch.inference_mode(False), torch.no_grad():
                path = Path(folder) / "track_transformer.onnx"
                example = tuple(t.detach().float().clone() for t in inputs)
                torch.onnx.export(_Predict(model), example, str(path), input_names=["image", "text", "query"],
                                  output_names=["tracks"], dynamo=True, opset_version=18, verbose=False)  # fmt: skip
                config = {
                    "INFERENCE_PRECISION_HINT": _HINTS[precision],
                    "INFERENCE_NUM_THREADS": torch.get_num_threads(),
                }
                compiled = ov.Core().compile_model(ov.Core().read_model(str(path)), "CPU", config)
        finally:
            model.train(was_training)
        stamp = _stamp(model)  # the exporter bumps the parameters' version counters: the stamp after it counts
        cache[stamp, *shapes] = compiled
    return cache[stamp, *shapes]
