"""anytraj: Any-point Trajectory Modeling (ATM) as a library and command-line tool."""

import os

# Headless rendering by default; must be set before MuJoCo is first imported.
os.environ.setdefault("MUJOCO_GL", "egl")

# MKL's AVX-512 kernels on AMD CPUs (2x faster fp32 matmuls there), opt-in; must run before torch is imported.
from anytraj import mkl_vendor

mkl_vendor.enable()

__version__ = "0.1.0"


def load_policy(path):
    """Rebuild a trained policy from its checkpoint folder (see `anytraj.policies.load_policy`)."""
    from anytraj.policies import load_policy as _load_policy

    return _load_policy(path)
