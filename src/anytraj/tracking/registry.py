"""Trackers by name: `make_tracker("lk", win_size=21)`.

Importing this module imports the built-in tracker modules, which register themselves with
`anytraj.tracking.base.register_tracker`; those modules import only `base`, never this one.
"""

from __future__ import annotations

from collections.abc import Mapping
from types import MappingProxyType
from typing import Any

from anytraj.tracking import cotracker, lk, sim  # noqa: F401 - the built-in trackers register on import
from anytraj.tracking.base import _REGISTERED, Tracker

# Every registered tracker class by name (read-only; register with `@register_tracker`).
TRACKERS: Mapping[str, type[Tracker]] = MappingProxyType(_REGISTERED)


def available_trackers() -> list[str]:
    return sorted(TRACKERS)


def make_tracker(name: str, **params: Any) -> Tracker:
    """Build a registered tracker by name ("sim", "lk", "cotracker")."""
    if name not in TRACKERS:
        raise ValueError(f"unknown tracker {name!r}; expected one of {available_trackers()}")
    return TRACKERS[name](**params)
