"""MKL's AVX-512 kernels on AMD CPUs (anytraj/mkl_vendor.py): on where it applies, off where asked or too late,
and the fp32 matmuls it selects exact to fp32 rounding. Each case in a fresh interpreter: the override only
acts before torch is loaded. (Its speed-up is measured in docs/benchmarks/training.md, not asserted here:
these hosts slow down by 2x for seconds at a time.)"""

from __future__ import annotations

import os
import subprocess
import sys

from anytraj import mkl_vendor

CHECK = """
import anytraj, torch
from anytraj import mkl_vendor
g = torch.Generator().manual_seed(0)
a, b = torch.randn(300, 700, generator=g), torch.randn(700, 500, generator=g)
error = ((a @ b).double() - a.double() @ b.double()).abs().max().item()
print(mkl_vendor.status()); print(error)
"""


def _run(code: str, **env: str) -> list[str]:
    out = subprocess.run([sys.executable, "-c", code], env={**os.environ, **env}, capture_output=True, text=True,
                         timeout=120, check=True)  # fmt: skip
    return out.stdout.strip().splitlines()


def test_the_override_applies_where_it_should_and_matmuls_stay_exact(tmp_path):
    vendor, flags = mkl_vendor._cpu()
    status, error = _run(CHECK, ANYTRAJ_CACHE_DIR=str(tmp_path), ANYTRAJ_MKL_AVX512="1")
    if vendor == "AuthenticAMD" and "avx512f" in flags:
        assert status.startswith("on (") and (tmp_path / "native" / mkl_vendor.LIBRARY).exists(), status
    else:
        assert status.startswith("not needed"), status
    assert float(error) < 1e-3  # fp32 sums of 700 products of unit normals: ~1e-5; a wrong kernel is far off
    off, error_off = _run(CHECK, ANYTRAJ_CACHE_DIR=str(tmp_path), ANYTRAJ_MKL_AVX512="0")
    assert off == "off (opt-in: ANYTRAJ_MKL_AVX512=1)" and float(error_off) < 1e-3
    code = "import torch, anytraj; from anytraj import mkl_vendor; print(mkl_vendor.status())"
    late = _run(code, ANYTRAJ_MKL_AVX512="1")
    assert late[0].startswith("off (torch was imported before anytraj") or late[0].startswith("not needed")


def test_this_test_process_chose_as_the_cli_does():
    """conftest imports anytraj before torch, so in-process runs compute as the CLI's subprocesses do (with the
    override asked for or not)."""
    assert not mkl_vendor.status().startswith("off (torch was imported"), mkl_vendor.status()
