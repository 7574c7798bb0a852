"""LIBERO (hf-libero 0.1.4 on robosuite 1.4.1): every task of its five suites, evaluated from the
official initial states, registered as env "libero".

Importing this folder registers the env from the task table; the `libero` package itself (an
optional install: `make libero`) loads only when an env is built.
"""

from __future__ import annotations

from anytraj.envs.factory import EnvSpec, register_env
from anytraj.envs.libero.env import ENV_NAME, SUITE_MAX_STEPS, LiberoEnv
from anytraj.envs.libero.package import assets_dir
from anytraj.envs.libero.task_table import SUITES, TASKS

INSTRUCTIONS = {task: entry["instruction"] for task, entry in TASKS.items()}
_TASK_INDEX = {task: i for i, task in enumerate(TASKS)}  # the table's order: fixed by its LIBERO version

SPEC = register_env(
    EnvSpec(
        name=ENV_NAME,
        env_cls=LiberoEnv,
        instructions=INSTRUCTIONS,
        suites=dict(SUITES),
        task_index=_TASK_INDEX.__getitem__,
        default_suite="libero_goal",
        description="LIBERO (hf-libero 0.1.4, robosuite 1.4.1; mounted Panda, OSC_POSE 7-D actions), "
        "suites libero_spatial/object/goal/10/90, evaluated from the 50 official initial states per task",
        title="LIBERO",
        fixed_initial_states=50,
        suite_horizons=SUITE_MAX_STEPS,
        check_installed=assets_dir,  # hf-libero and the scene assets, found without importing LIBERO
    )
)

__all__ = ["SPEC", "SUITE_MAX_STEPS", "LiberoEnv"]
