"""robosuite task ids, language instructions and named suites.

An anytraj task id names a robosuite environment and the arm that does it, `<task>-<robot>`,
e.g. "Lift-Panda", "PickPlaceCan-UR5e": the robot is part of the task, so every command that
takes a task list (collect, annotate, train, eval, benchmark) can mix arms without a new option.
The instruction belongs to the task (the same for every arm). Registered with the env factory
in `envs/robosuite/__init__.py`; resolve names through `anytraj.envs.resolve_tasks`.
"""

from __future__ import annotations

# robosuite environment -> one imperative sentence, written from what its success check tests.
TASK_INSTRUCTIONS: dict[str, str] = {
    "Lift": "lift the red cube",
    "Stack": "stack the red cube on the green cube",
    "PickPlaceCan": "pick up the can and put it in the front right part of the right bin",
}

# Arms with their robosuite default grippers: Panda - PandaGripper, UR5e - Robotiq85, IIWA -
# Robotiq140. (Sawyer does not load in robosuite 1.4.1 with MuJoCo 3.3: "mesh volume is too
# small: robot0_head_1".)
ROBOTS: tuple[str, ...] = ("Panda", "UR5e", "IIWA")

# Embodiments that exist only in the pictures: an arm's physics and expert, drawn differently.
# "GripperOnly": the Panda with its arm links, base and mount hidden, only the gripper drawn - a
# manipulator unlike any arm, moving as the Panda's expert moves (the different-embodiment videos of
# the cross-embodiment experiment, in the spirit of the paper's human videos).
VIEW_ONLY_EMBODIMENTS: dict[str, str] = {"GripperOnly": "Panda"}

# Every task id, in a fixed order that only ever grows at the end: `task_index` (from which
# episode seeds derive) is the position here, so collected datasets keep their seeds.
TASK_IDS: tuple[str, ...] = tuple(f"{task}-{robot}" for task in TASK_INSTRUCTIONS for robot in ROBOTS) + tuple(
    f"{task}-{embodiment}" for task in TASK_INSTRUCTIONS for embodiment in VIEW_ONLY_EMBODIMENTS
)

INSTRUCTIONS: dict[str, str] = {task_id: TASK_INSTRUCTIONS[task_id.split("-")[0]] for task_id in TASK_IDS}

SUITES: dict[str, tuple[str, ...]] = {
    # One arm (or view-only embodiment), every task.
    **{
        robot.lower(): tuple(f"{task}-{robot}" for task in TASK_INSTRUCTIONS)
        for robot in (*ROBOTS, *VIEW_ONLY_EMBODIMENTS)
    },
    # One task, every physical arm (cross-embodiment).
    **{task.lower(): tuple(f"{task}-{robot}" for robot in ROBOTS) for task in TASK_INSTRUCTIONS},
    "all": TASK_IDS,
}
DEFAULT_SUITE = "panda"

_BY_LOWER = {task_id.lower(): task_id for task_id in TASK_IDS}


def split_task(task_id: str) -> tuple[str, str]:
    """ "Lift-Panda" -> ("Lift", "Panda")."""
    task, _, robot = task_id.partition("-")
    return task, robot


def canonical_task(name: str) -> str:
    """Task ids are matched case-insensitively: "lift-panda" -> "Lift-Panda"."""
    return _BY_LOWER.get(name.strip().lower(), name.strip())


def task_index(task_id: str) -> int:
    return TASK_IDS.index(task_id)
