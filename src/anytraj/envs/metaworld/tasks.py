"""Meta-World task names, language instructions and named suites.

anytraj names a Meta-World task without its version suffix ("drawer-open"); the simulator
name is `f"{task}-v3"`. Every one of the 50 MT50 tasks has a human-written instruction.
Registered with the env factory in `envs/metaworld/__init__.py`; resolve names through
`anytraj.envs.resolve_tasks`.
"""

from __future__ import annotations

METAWORLD_VERSION_SUFFIX = "-v3"

# One imperative sentence per MT50 task, written from what the task's reward checks.
INSTRUCTIONS: dict[str, str] = {
    "assembly": "put the ring on the peg",
    "basketball": "dunk the basketball into the hoop",
    "bin-picking": "move the cube from the left bin into the right bin",
    "box-close": "put the lid on the box",
    "button-press-topdown": "press the button from the top",
    "button-press-topdown-wall": "press the button from the top behind the wall",
    "button-press": "press the button from the front",
    "button-press-wall": "press the button from the front behind the wall",
    "coffee-button": "press the button on the coffee machine",
    "coffee-pull": "pull the mug out from the coffee machine",
    "coffee-push": "push the mug under the coffee machine",
    "dial-turn": "turn the dial",
    "disassemble": "take the ring off the peg",
    "door-close": "close the door",
    "door-lock": "lock the door by turning the lock down",
    "door-open": "open the door",
    "door-unlock": "unlock the door by turning the lock up",
    "hand-insert": "put the hand into the hole",
    "drawer-close": "close the drawer",
    "drawer-open": "open the drawer",
    "faucet-open": "turn the faucet on by rotating it to the left",
    "faucet-close": "turn the faucet off by rotating it to the right",
    "hammer": "hammer the nail into the wall",
    "handle-press-side": "press the handle down from the side",
    "handle-press": "press the handle down",
    "handle-pull-side": "pull the handle up from the side",
    "handle-pull": "pull the handle up",
    "lever-pull": "pull the lever up",
    "pick-place-wall": "pick up the puck and place it at the goal behind the wall",
    "pick-out-of-hole": "pick the peg out of the hole",
    "pick-place": "pick up the puck and place it at the goal",
    "plate-slide": "slide the plate into the cabinet",
    "plate-slide-side": "slide the plate sideways into the cabinet",
    "plate-slide-back": "slide the plate out of the cabinet",
    "plate-slide-back-side": "slide the plate sideways out of the cabinet",
    "peg-insert-side": "insert the peg into the hole from the side",
    "peg-unplug-side": "unplug the peg from the side",
    "soccer": "kick the ball into the goal",
    "stick-push": "grab the stick and push the box with it",
    "stick-pull": "grab the stick and pull the box with it",
    "push": "push the puck to the goal",
    "push-wall": "push the puck around the wall to the goal",
    "push-back": "push the puck backwards to the goal",
    "reach": "reach the goal position",
    "reach-wall": "reach the goal position behind the wall",
    "shelf-place": "place the puck on the shelf",
    "sweep-into": "sweep the puck into the hole",
    "sweep": "sweep the puck off the table",
    "window-open": "open the window by sliding it to the left",
    "window-close": "close the window by sliding it to the right",
}

MT50: tuple[str, ...] = tuple(INSTRUCTIONS)

SUITES: dict[str, tuple[str, ...]] = {
    # The ten MT10 tasks, in Meta-World's order.
    "mw10": (
        "reach",
        "push",
        "pick-place",
        "door-open",
        "drawer-open",
        "drawer-close",
        "button-press-topdown",
        "peg-insert-side",
        "window-open",
        "window-close",
    ),
    # Three tasks whose experts succeed in under ~100 steps: for demos and tests.
    "mw3": ("reach", "drawer-close", "button-press-topdown"),
    "mt50": MT50,
}


def canonical_task(name: str) -> str:
    """Strip the version suffix, "reach-v3" -> "reach": users may give Meta-World's own names."""
    return name.removesuffix(METAWORLD_VERSION_SUFFIX)


def task_index(task: str) -> int:
    """Stable index of a task in MT50: seeds derive from it, so a task gets the same
    episodes whichever suite it is collected in."""
    return MT50.index(task)


def instruction(task: str) -> str:
    if task not in INSTRUCTIONS:
        raise ValueError(f"unknown Meta-World task {task!r}")
    return INSTRUCTIONS[task]
