"""Baseline health checks: does a baseline do what its method is for, on held-out data, before it is compared?

A plug-in registers a rule with its policy (`register_policy(..., health=rule)`); the benchmark calls it for
every (method, seed) of a results folder when it assembles the results, stores the checks in the entry's
`health.json` and shows them in the report's "Baseline health" table, where a failed check marks the method in
every results table. A rule only reads what the benchmark already measured on held-out data:

    def rule(inputs: HealthInputs) -> list[HealthCheck]:
        mine, bar = inputs.offline_error(), inputs.mean_action_error()
        return [below("held-out action error below the constant mean action's", mine, bar, "...")]

A check whose input was not measured (an older entry, a stage that reports less) has `passed = None`:
"not measured", never a pass.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

# The name under which a held-out report states the constant mean action's error (any upstream stage or the
# offline evaluation may measure it: it is a property of the held-out split, in the policies' action units).
MEAN_ACTION_METRIC = "held-out action MSE, mean action"


@dataclass(frozen=True)
class HealthCheck:
    check: str  # what must hold, in words
    value: float | None  # what was measured (None: not measured)
    bar: float | None  # what it is compared with
    passed: bool | None  # None: not measured
    detail: str = ""  # how value and bar were measured

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class HealthInputs:
    """What one (method, seed) of a results folder measured on held-out data, and what it is compared with."""

    method: str
    seed: int
    # method -> seed -> {"split", "errors": {task | "all": {"mse", variants..., "frames"}}}: every method's
    # held-out action errors (the results' "offline_action_mse"), so a rule can compare with BC's
    offline: dict[str, dict[int, dict[str, Any]]]
    # upstream kind -> its stored summary ({"metrics": {...}, "note"}), the stages this results folder holds
    pretraining: dict[str, dict[str, Any]] = field(default_factory=dict)
    # upstream kind -> its training curve (metrics.jsonl entries), where the results folder keeps one
    curves: dict[str, list[dict[str, Any]]] = field(default_factory=dict)
    # this entry's policy config.json, where the results folder keeps the checkpoint (None otherwise)
    policy_config: dict[str, Any] | None = None

    def offline_error(self, method: str | None = None, variant: str = "mse", seed: int | None = None) -> float | None:
        """A method's held-out action error over all held-out frames (this method and seed by default)."""
        record = self.offline.get(method or self.method, {}).get(self.seed if seed is None else seed)
        value = ((record or {}).get("errors", {}).get("all") or {}).get(variant)
        return float(value) if value is not None else None

    def mean_action_error(self) -> float | None:
        """The constant (training-mean) action's held-out error: measured by the offline evaluation since it
        reports it, else by any stored stage that reports it under MEAN_ACTION_METRIC (the same held-out split)."""
        own = self.offline_error(variant="mse_mean_action")
        if own is not None:
            return own
        stated = (self.stage_metric(kind, MEAN_ACTION_METRIC) for kind in self.pretraining)
        return next((value for value in stated if value is not None), None)

    def stage_metric(self, kind: str, metric: str) -> float | None:
        value = ((self.pretraining.get(kind) or {}).get("metrics") or {}).get(metric)
        return float(value) if isinstance(value, int | float) and math.isfinite(value) else None


HealthRule = Callable[[HealthInputs], list[HealthCheck]]


def below(check: str, value: float | None, bar: float | None, detail: str = "") -> HealthCheck:
    """value < bar (lower is better), or not measured when either is missing."""
    passed = None if value is None or bar is None else bool(value < bar)
    return HealthCheck(check, value, bar, passed, detail)


def at_most(check: str, value: float | None, bar: float | None, detail: str = "") -> HealthCheck:
    """value <= bar, or not measured when either is missing."""
    passed = None if value is None or bar is None else bool(value <= bar)
    return HealthCheck(check, value, bar, passed, detail)


def above(check: str, value: float | None, bar: float | None, detail: str = "") -> HealthCheck:
    """value > bar (higher is better), or not measured when either is missing."""
    passed = None if value is None or bar is None else bool(value > bar)
    return HealthCheck(check, value, bar, passed, detail)


def flat_curve(
    check: str, curve: list[dict[str, Any]], key: str, window: float = 0.2, tolerance: float = 0.01
) -> HealthCheck:
    """Converged by the budget rule's measure: over the last `window` of the curve's steps, `key` improved by
    less than `tolerance` (relative). value = that relative improvement, bar = tolerance."""
    points = [(e["step"], float(e[key])) for e in curve if isinstance(e.get(key), int | float) and "step" in e]
    if len(points) < 3:
        return HealthCheck(check, None, tolerance, None, f"no {key} curve stored")
    last_step = points[-1][0]
    start = last_step - window * (last_step - points[0][0])
    before = [v for s, v in points if s <= start]
    reference = before[-1] if before else points[0][1]
    improvement = (reference - points[-1][1]) / abs(reference) if reference else 0.0
    detail = f"{key} {reference:.4g} at step {start:.0f} -> {points[-1][1]:.4g} at step {last_step} (last {window:.0%})"
    return HealthCheck(check, improvement, tolerance, bool(improvement < tolerance), detail)


def summarize_health(checks: list[dict[str, Any]]) -> bool | None:
    """True when every measured check passed and one was measured, False when any failed, None when none ran."""
    measured = [c["passed"] for c in checks if c.get("passed") is not None]
    if any(p is False for p in measured):
        return False
    return True if measured else None
