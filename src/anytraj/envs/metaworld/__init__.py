"""Meta-World (MT50 tasks, scripted experts), registered as env "metaworld".

Importing this folder registers the env; the `metaworld` package itself loads only when an env
is built.
"""

from __future__ import annotations

from anytraj.envs.factory import EnvSpec, register_env
from anytraj.envs.metaworld.env import ENV_NAME, MetaWorldEnv
from anytraj.envs.metaworld.tasks import INSTRUCTIONS, SUITES, canonical_task, task_index

SPEC = register_env(
    EnvSpec(
        name=ENV_NAME,
        env_cls=MetaWorldEnv,
        instructions=INSTRUCTIONS,
        suites=SUITES,
        task_index=task_index,  # MT50.index: every collected dataset keeps its seeds
        default_suite="mw3",
        description="Meta-World 3 (Sawyer arm, 4-D actions in [-1, 1]), 50 MT50 tasks with scripted experts",
        title="Meta-World",
        canonical_task=canonical_task,
    )
)

__all__ = ["SPEC", "MetaWorldEnv"]
