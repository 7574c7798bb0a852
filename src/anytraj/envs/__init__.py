"""Simulators behind one factory: `make(env_name, task, **kwargs)` returns a `gymnasium.Env`.

A simulator is one folder here plus one `register_env` call in it; importing `anytraj.envs`
registers every built-in one (cheaply: simulator packages load when an env is built).
"""

from __future__ import annotations

# Each simulator folder registers itself with the factory on import (see its __init__).
from anytraj.envs import libero, metaworld, robosuite  # noqa: F401
from anytraj.envs.base import Obs, RobotEnv, SimulatorStateEnv
from anytraj.envs.factory import (
    DEFAULT_ENV,
    EnvSpec,
    available_envs,
    env_from_episode,
    env_name_of,
    env_spec,
    make,
    register_env,
    resolve_tasks,
)

__all__ = [
    "DEFAULT_ENV",
    "EnvSpec",
    "Obs",
    "RobotEnv",
    "SimulatorStateEnv",
    "available_envs",
    "env_from_episode",
    "env_name_of",
    "env_spec",
    "make",
    "register_env",
    "resolve_tasks",
]
