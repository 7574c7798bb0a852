"""Ablations as the plug-ins declare them: a group (what `anytraj benchmark --ablations` asks for) and the
method variants it adds, computed from the benchmark's configuration (e.g. its `ablation_labeled` counts).

    register_ablation("fusion", lambda cfg: [
        Variant("atm_early", "atm", "ATM, tracks only as spatial tokens", overrides=(("late_fusion", False),)),
    ])

The benchmark turns each variant into a method (benchmark/methods.py) that reuses every stage it shares with
the main methods. Groups keep their registration order, and so do the variants in results.json.

The experiments' method lists are declared the same way, by the plug-in whose claim the experiment tests:

    register_experiment("cross_embodiment", ExperimentMethods(methods=("atm", "bc"), ablations=("videos",), ...))

so that the benchmark's and the experiments' code name no method (`experiment_methods(name)` reads them).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class Variant:
    """One policy variant: its name in results.json and how it is built."""

    name: str
    policy: str  # a registered policy name
    description: str = ""
    overrides: tuple[tuple[str, Any], ...] = ()  # policy config fields
    labeled_per_task: int | None = None  # None: the benchmark's labeled_per_task
    # (kind, stage) pairs: where a needed upstream kind comes from when not from the stage of the same name
    upstream: tuple[tuple[str, str], ...] = ()


_GROUPS: dict[str, Callable[[Any], list[Variant]]] = {}


def register_ablation(group: str, variants: Callable[[Any], list[Variant]]) -> None:
    """Make `group` an ablation: `variants(benchmark_config)` -> the variants it adds. Registering the same
    function again is a no-op; another one under a taken name is refused."""
    known = _GROUPS.get(group)
    if known is not None and known is not variants:
        raise ValueError(f"ablation group {group!r} is already registered")
    _GROUPS[group] = variants


def unregister_ablation(group: str) -> None:
    """Forget a group (a test's toy ablation); unknown groups are ignored."""
    _GROUPS.pop(group, None)


def registered_ablations() -> list[str]:
    """The groups, in registration order."""
    return list(_GROUPS)


def ablation_variants(group: str, config: Any) -> list[Variant]:
    if group not in _GROUPS:
        raise ValueError(f"unknown ablation {group!r}; expected one of {registered_ablations()}")
    return list(_GROUPS[group](config))


@dataclass(frozen=True)
class ExperimentMethods:
    """The methods an experiment compares, as the plug-in whose claim it tests declares them."""

    methods: tuple[str, ...]  # registered policies, trained in a full run
    ablations: tuple[str, ...] = ()  # ablation groups whose variants join them
    # Methods whose inputs hold none of the experiment's varied data (e.g. cross-embodiment: none of the source's
    # videos): the same computation in every run of the experiment, so a run may take them from another's results.
    source_free: tuple[str, ...] = ()
    trained_beside_reused: tuple[str, ...] = ()  # what a run trains when it takes `source_free` from another run


_EXPERIMENTS: dict[str, ExperimentMethods] = {}


def register_experiment(name: str, methods: ExperimentMethods) -> None:
    """Declare the methods of experiment `name` ("comparison": the benchmark's default methods). The same
    declaration again is a no-op; another one under a taken name is refused."""
    known = _EXPERIMENTS.get(name)
    if known is not None and known != methods:
        raise ValueError(f"experiment {name!r} already declares its methods: {known}")
    _EXPERIMENTS[name] = methods


def experiment_methods(name: str) -> ExperimentMethods:
    """What experiment `name`'s plug-in declared (importing `anytraj.policies` registers the built-in ones)."""
    import anytraj.policies  # noqa: F401  (the plug-ins register on import)

    if name not in _EXPERIMENTS:
        raise ValueError(f"no plug-in declares the methods of experiment {name!r}; declared: {sorted(_EXPERIMENTS)}")
    return _EXPERIMENTS[name]
