"""bf16 on CPU at the speed of its matmuls: the weights cast once, and attention written as matmuls.

Measured on an AMD EPYC with AVX-512 bf16 (docs/benchmarks/policy.md), the paper track transformer's
bf16 autocast inference spent about a third of its time outside its matmuls, in two places:
- autocast casts every Linear / Conv weight to bf16 again on every call (its cast cache lives only as
  long as the outermost autocast block, i.e. one control step): 15 M parameters read and written per
  step. `bf16_weights` keeps a bf16 copy of each weight beside the fp32 one, made again only when
  the fp32 weight changes (an optimizer step or a load bumps its version).
- PyTorch's fused CPU attention kernel is slower in bf16 than in fp32 at these sizes (193 tokens,
  head width 48: 2.7 ms vs 2.0 ms a layer), while the same attention as two bf16 batched matmuls and a
  bf16 softmax takes 1.0 ms. `attention` takes that route for bf16 on CPU and SDPA everywhere else.

Both change only bf16 numerics (fp32 takes exactly the path it took before); the bf16 path's deviation
from fp32 is checked against plain autocast's in tests/test_bf16_inference.py.

`compiled` adds torch.compile (inductor) on request (ANYTRAJ_COMPILE_INFERENCE=1): the paper track
transformer's bf16 step 11 % faster again (docs/benchmarks/bf16_paths.md), for 3-16 s of compilation per
process and input shape; off by default, since most runs are short or fp32.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable, Iterator
from typing import Any

import torch
import torch.nn.functional as F  # noqa: N812 (the PyTorch idiom)
from torch import nn

# The layers whose weights autocast casts to bf16 (the matmul-like ones); norms and embeddings stay fp32.
CAST_LAYERS = (nn.Linear, nn.Conv1d, nn.Conv2d, nn.Conv3d)
# (weight or bias name) -> ((version, data pointer) of the fp32 tensor, its bf16 copy), per layer.
_CACHE_ATTRIBUTE = "_bf16_weight_cache"


def attention(
    q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, mask: torch.Tensor | None = None, dropout_p: float = 0.0
) -> torch.Tensor:
    """Scaled dot-product attention, q, k, v (B, h, N, d), boolean `mask` broadcastable to (B, h, N, N) with
    True = attend -> (B, h, N, d). bf16 on CPU without dropout: two batched matmuls and a softmax in bf16
    (autocast off: it would run the softmax in fp32, 5x slower here); else `F.scaled_dot_product_attention`."""
    if q.dtype != torch.bfloat16 or q.device.type != "cpu" or dropout_p > 0.0 or not fast_path_enabled():
        return F.scaled_dot_product_attention(q, k, v, attn_mask=mask, dropout_p=dropout_p)
    with torch.autocast("cpu", enabled=False):
        k, v = k.to(q.dtype), v.to(q.dtype)
        scores = (q * q.shape[-1] ** -0.5) @ k.transpose(-1, -2)  # (B, h, N, N)
        if mask is not None:
            scores = scores.masked_fill(~mask, float("-inf"))
        return scores.softmax(dim=-1) @ v  # (B, h, N, d); the softmax accumulates in fp32 internally


# Set to "0" to take plain bf16 autocast instead (every weight cast per call, SDPA attention): for
# comparing the two paths, or should a future torch make SDPA the faster one again.
FAST_PATH_ENV = "ANYTRAJ_BF16_FAST_PATH"


# Set to "1" to run the track transformer's inference through torch.compile (`compiled`).
COMPILE_ENV = "ANYTRAJ_COMPILE_INFERENCE"
_COMPILED_ATTRIBUTE = "_compiled_methods"


def fast_path_enabled() -> bool:
    return os.environ.get(FAST_PATH_ENV, "1") != "0"


def compiled(module: nn.Module, method: str) -> Callable[..., Any]:
    """`module.<method>`, through torch.compile when ANYTRAJ_COMPILE_INFERENCE=1 (compiled once per module, and
    by torch again per input shape and dtype), else as it is."""
    if os.environ.get(COMPILE_ENV, "0") != "1":
        return getattr(module, method)
    cache = module.__dict__.setdefault(_COMPILED_ATTRIBUTE, {})
    if method not in cache:
        cache[method] = torch.compile(getattr(module, method), dynamic=False)
    return cache[method]


@contextlib.contextmanager
def inference_autocast(precision: str, *modules: nn.Module | None) -> Iterator[None]:
    """Inference of `modules` in `precision` ("fp32" or "bf16", on CPU): bf16 autocast with the weights
    already cast (`bf16_weights`); fp32 runs as it is."""
    bf16 = precision == "bf16"
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16), bf16_weights(*modules, enabled=bf16):
        yield


@contextlib.contextmanager
def bf16_weights(*modules: nn.Module | None, enabled: bool = True) -> Iterator[None]:
    """Inside the block every Linear / Conv weight and bias of `modules` is its cached bf16 copy, so bf16
    autocast finds it already cast; the fp32 tensors are put back after. For inference only (the copies take
    no gradient), and one thread at a time per module (the policy server runs inference on one thread).
    `enabled=False` (fp32), or ANYTRAJ_BF16_FAST_PATH=0, is a no-op."""
    enabled = enabled and fast_path_enabled()
    layers = {
        id(m): m
        for module in modules
        if enabled and module is not None
        for m in module.modules()
        if isinstance(m, CAST_LAYERS)
    }
    saved = [(layer, dict(layer._parameters)) for layer in layers.values()]
    try:
        for layer, params in saved:
            for name, param in params.items():
                if param is not None and param.dtype == torch.float32:
                    layer._parameters[name] = _bf16_copy(layer, name, param)
        yield
    finally:
        for layer, params in saved:
            layer._parameters.update(params)


def _bf16_copy(layer: nn.Module, name: str, param: torch.Tensor) -> torch.Tensor:
    if param.is_inference():  # no version counter to tell a changed weight by: cast it every time, as autocast does
        return param.to(torch.bfloat16)
    cache = layer.__dict__.setdefault(_CACHE_ATTRIBUTE, {})
    stamp = (param._version, param.data_ptr())
    hit = cache.get(name)
    if hit is None or hit[0] != stamp:
        with torch.inference_mode(False), torch.no_grad():  # an ordinary tensor, whatever mode the caller is in
            hit = cache[name] = (stamp, nn.Parameter(param.detach().to(torch.bfloat16), requires_grad=False))
    return hit[1]
