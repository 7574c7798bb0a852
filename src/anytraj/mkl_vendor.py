"""MKL's AVX-512 kernels on AMD CPUs, opt-in (ANYTRAJ_MKL_AVX512=1), turned on when anytraj is imported.

torch's CPU wheel computes fp32 matmuls (every Linear's forward and backward) in Intel MKL, which takes its
AVX-512 code path only on a CPU it identifies as Intel: on an AMD EPYC with AVX-512 (Zen 4) it runs its AVX2
path at less than half the speed. Measured here (2048x2048 fp32 matmul, 2 cores): 125-154 GFLOP/s, and 308-378
with this module; oneDNN's fp32 linear reaches 344, OpenVINO's 357, so the AVX2 path was the outlier. MKL asks
its `mkl_serv_intel_cpu_true()`; a library of one function answering 1, loaded with RTLD_GLOBAL before torch
loads MKL, is found first. Its effect on training: docs/benchmarks/training.md.

It applies when ANYTRAJ_MKL_AVX512=1, the CPU is AMD with AVX-512, torch is not imported yet (import anytraj
first: loaded after torch, the override has no effect), and a C compiler (`cc`) can build the library once into
the cache folder (ANYTRAJ_CACHE_DIR, default ~/.cache/anytraj). `status()` says what happened; results record
it. fp32 results then differ from MKL's AVX2 path at rounding level (another kernel), as they differ between
any two CPU kinds: a comparison's runs come from one setting, as from one kind of CPU. Opt-in because the
setting follows the import order (a script that imports torch first computes differently from the CLI) and
because a full test run with it on ended killed for memory (22 GB; not yet explained): both to settle first.

Layer 0: imports nothing from anytraj, and nothing that loads torch.
"""

from __future__ import annotations

import ctypes
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

SWITCH_ENV = "ANYTRAJ_MKL_AVX512"
CACHE_ENV = "ANYTRAJ_CACHE_DIR"  # as training/precision.py names it
SOURCE = "int mkl_serv_intel_cpu_true(void) { return 1; }\n"
LIBRARY = "libanytraj_mkl_intel_cpu.so"

_status = "not tried"


def status() -> str:
    """What `enable()` did in this process: "on (...)" or why not."""
    return _status


def enable() -> str:
    """Load the override where it applies (see the module docstring); returns and keeps the status."""
    global _status
    _status = _why_not() or _load()
    return _status


def _why_not() -> str | None:
    if os.environ.get(SWITCH_ENV, "0") != "1":
        return f"off (opt-in: {SWITCH_ENV}=1)"
    vendor, flags = _cpu()
    if vendor != "AuthenticAMD" or "avx512f" not in flags:
        return "not needed (MKL picks its own kernels on this CPU)"
    if "torch" in sys.modules:
        return "off (torch was imported before anytraj: MKL had already chosen its kernels)"
    return None


def _load() -> str:
    try:
        path = _library()
        ctypes.CDLL(str(path), mode=ctypes.RTLD_GLOBAL)
    except (OSError, subprocess.SubprocessError) as error:
        return f"off (could not build or load the override: {error})"
    return f"on (MKL's AVX-512 kernels on this AMD CPU, via {path})"


def _library() -> Path:
    """The compiled override in the cache folder, built there (atomically) the first time."""
    folder = Path(os.environ.get(CACHE_ENV) or Path.home() / ".cache" / "anytraj") / "native"
    path = folder / LIBRARY
    if path.exists():
        return path
    compiler = shutil.which("cc") or shutil.which("gcc")
    if compiler is None:
        raise OSError("no C compiler (cc) on PATH")
    folder.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=folder) as tmp:
        source, built = Path(tmp) / "override.c", Path(tmp) / LIBRARY
        source.write_text(SOURCE)
        subprocess.run([compiler, "-shared", "-fPIC", "-O2", "-o", str(built), str(source)], check=True,
                       capture_output=True, timeout=60)  # fmt: skip
        os.replace(built, path)  # another process building it too replaces it with the same library
    return path


def cpu_fields() -> dict[str, str]:
    """/proc/cpuinfo's fields of the first CPU ("model name", "vendor_id", "flags", ...); {} where unreadable.
    (Here, at layer 0, since this module must read them before torch loads; training/precision.py reads them too.)"""
    fields: dict[str, str] = {}
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            fields.setdefault(key.strip(), value.strip())
    except OSError:
        pass
    return fields


def _cpu() -> tuple[str, frozenset[str]]:
    fields = cpu_fields()
    return fields.get("vendor_id", ""), frozenset(fields.get("flags", "").split())
