"""anytraj: Any-point Trajectory Modeling (ATM) as a library and command-line tool."""

import os

# Headless rendering by default; must be set before MuJoCo is first imported.
os.environ.setdefault("MUJOCO_GL", "egl")

__version__ = "0.1.0"
