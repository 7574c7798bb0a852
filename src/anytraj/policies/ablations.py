"""Ablations as the plug-ins declare them: a group (what `anytraj benchmark --ablations` asks for) and the
method variants it adds, computed from the benchmark's configuration (e.g. its `ablation_labeled` counts).

    register_ablation("fusion", lambda cfg: [
        Variant("atm_early", "atm", "ATM, tracks only as spatial tokens", overrides=(("late_fusion", False),)),
    ])

The benchmark turns each variant into a method (benchmark/methods.py) that reuses every stage it shares with
the main methods. Groups keep their registration order, and so do the variants in results.json.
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
