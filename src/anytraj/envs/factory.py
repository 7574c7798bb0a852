"""One registry of simulators: `make(env_name, task)` and everything that names tasks.

A simulator registers an `EnvSpec` (its env class, tasks with instructions, named suites and a
stable per-task index for seeds) from its own folder, e.g. `envs/metaworld/__init__.py`.
Everything else (collection, tracking, evaluation, the benchmark, the CLI) goes through the
functions here, with the env name a dataset stores in its `env_args`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from anytraj.envs.base import RobotEnv, SimulatorStateEnv

DEFAULT_ENV = "metaworld"  # the project's default simulator; the one place it is named


@dataclass(frozen=True)
class EnvSpec:
    """A registered simulator."""

    name: str  # what `make` and datasets' env_args call it, e.g. "metaworld"
    env_cls: type[RobotEnv]  # called as env_cls(task, **kwargs)
    instructions: dict[str, str]  # every task it knows -> its language instruction
    suites: dict[str, tuple[str, ...]]  # named task lists, e.g. "mw10"
    task_index: Callable[[str], int]  # stable per-task index: episode seeds derive from it
    default_suite: str | None = None  # the suite a CLI command runs when given none
    description: str = ""  # one line for `anytraj tasks`
    title: str = ""  # human name in messages, e.g. "Meta-World" (default: `name`)
    canonical_task: Callable[[str], str] | None = None  # e.g. strip a version suffix: "reach-v3" -> "reach"
    # Official initial states per task that evaluation episode e starts from (LIBERO: 50); 0: seeded scenes.
    fixed_initial_states: int = 0
    # A suite's customary episode budget (LIBERO: goal 300, ...): the benchmark's horizon unless set.
    suite_horizons: dict[str, int] | None = None
    # Raises a one-line ValueError when the simulator's optional install is missing (LIBERO's package or
    # assets), so that a run stops before it writes anything rather than when it first builds an env.
    check_installed: Callable[[], object] | None = None

    @property
    def display_name(self) -> str:
        return self.title or self.name

    def canonical(self, task: str) -> str:
        task = task.strip()
        return self.canonical_task(task) if self.canonical_task else task


_REGISTRY: dict[str, EnvSpec] = {}


def register_env(spec: EnvSpec) -> EnvSpec:
    """Add a simulator. Registering an equal spec again is a no-op (modules may be re-imported)."""
    known = _REGISTRY.get(spec.name)
    if known is not None and known != spec:
        raise ValueError(f"env name {spec.name!r} is already registered by {known.env_cls.__qualname__}")
    if spec.default_suite is not None and spec.default_suite not in spec.suites:
        raise ValueError(f"{spec.name}: default suite {spec.default_suite!r} is not one of {sorted(spec.suites)}")
    for suite, tasks in spec.suites.items():
        unknown = [t for t in tasks if t not in spec.instructions]
        if unknown:
            raise ValueError(f"{spec.name}: suite {suite!r} names tasks without an instruction: {unknown}")
    _REGISTRY[spec.name] = spec
    return spec


def available_envs() -> list[str]:
    return sorted(_REGISTRY)


def env_spec(name: str) -> EnvSpec:
    if name not in _REGISTRY:
        raise ValueError(f"unknown env {name!r}; registered envs: {', '.join(available_envs()) or 'none'}")
    return _REGISTRY[name]


def check_installed(env_name: str) -> None:
    """The simulator's install check (see `EnvSpec.check_installed`); a no-op for the built-in ones."""
    spec = env_spec(env_name)
    if spec.check_installed is not None:
        spec.check_installed()


def make(env_name: str, task: str, **kwargs: Any) -> RobotEnv:
    """A new env of one task, e.g. `make("metaworld", "drawer-open", image_size=128)`."""
    spec = env_spec(env_name)
    name = spec.canonical(task)
    if name not in spec.instructions:
        raise ValueError(f"unknown {spec.display_name} task {task!r}; {_known_tasks(spec)}")
    return spec.env_cls(name, **kwargs)


def env_from_episode(episode: Any) -> SimulatorStateEnv:
    """A new env in the scene of a stored episode (from `anytraj collect`), ready for
    `set_state(episode.states[t])`; the simulator is the one named in its sim/ attrs."""
    simulator = episode.sim_attrs.get("simulator")
    if simulator is None:
        raise ValueError(
            f"episode of task {episode.task!r} names no simulator (sim/ attr 'simulator'): it holds no "
            "stored simulator scene and cannot be re-rendered; collect it with `anytraj collect`"
        )
    spec = env_spec(str(simulator))
    if not issubclass(spec.env_cls, SimulatorStateEnv):
        raise ValueError(f"env {spec.name!r} cannot save or restore simulator state, so it cannot rebuild episodes")
    return spec.env_cls.from_episode(episode)


def env_name_of(env_args: dict[str, Any]) -> str:
    """The registered env a dataset (or checkpoint) was recorded in, from its `env_args`;
    files without an "env_name" (e.g. hand-made or imported ones) count as `DEFAULT_ENV`."""
    return str(env_args.get("env_name", DEFAULT_ENV))


def resolve_tasks(
    suite: str | None = None, tasks: str | list[str] | None = None, env_name: str = DEFAULT_ENV
) -> list[str]:
    """Turn `--suite NAME` or `--tasks a,b,c` into a list of validated task names of one env.

    `--tasks` wins when both are given. Names are canonicalized (Meta-World: `-v3` may be given).
    """
    spec = env_spec(env_name)
    if tasks:
        names = tasks.split(",") if isinstance(tasks, str) else list(tasks)
        names = [spec.canonical(n) for n in names if n.strip()]
        unknown = [n for n in names if n not in spec.instructions]
        if unknown:
            raise ValueError(f"unknown {spec.display_name} task(s) {unknown}; {_known_tasks(spec)}")
        if len(set(names)) != len(names):
            raise ValueError(f"task list {names} names a task twice")
        return names
    if suite is None:
        raise ValueError("give a suite (--suite) or a task list (--tasks)")
    if suite not in spec.suites:
        raise ValueError(f"unknown suite {suite!r} of {spec.display_name}; expected one of {sorted(spec.suites)}")
    return list(spec.suites[suite])


def _known_tasks(spec: EnvSpec) -> str:
    tasks = list(spec.instructions)
    shown = ", ".join(tasks[:4]) + (", ..." if len(tasks) > 4 else "")
    return f"expected {spec.display_name} task names such as {shown} (see `anytraj tasks`)"
