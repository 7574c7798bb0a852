"""robosuite (Lift, Stack, PickPlaceCan with the Panda, UR5e and IIWA arms, waypoint experts),
registered as env "robosuite".

Importing this folder registers the env; the `robosuite` package itself loads only when an env
is built. Install it with `make install` (robosuite 1.4.1 without its dependencies, which would
replace MuJoCo and the headless OpenCV, plus the `robosuite` extra of pyproject.toml).
"""

from __future__ import annotations

from anytraj.envs.factory import EnvSpec, register_env
from anytraj.envs.robosuite.env import ENV_NAME, RobosuiteEnv
from anytraj.envs.robosuite.tasks import DEFAULT_SUITE, INSTRUCTIONS, SUITES, canonical_task, task_index

SPEC = register_env(
    EnvSpec(
        name=ENV_NAME,
        env_cls=RobosuiteEnv,
        instructions=INSTRUCTIONS,
        suites=SUITES,
        task_index=task_index,  # position in TASK_IDS, which only grows at the end
        default_suite=DEFAULT_SUITE,
        description="robosuite 1.4.1 (Panda, UR5e, IIWA; OSC_POSE, 7-D actions in [-1, 1]), "
        "Lift / Stack / PickPlaceCan with waypoint experts; task ids <task>-<robot>",
        title="robosuite",
        canonical_task=canonical_task,
    )
)

__all__ = ["SPEC", "RobosuiteEnv"]
