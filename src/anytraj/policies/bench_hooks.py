"""What a policy plug-in adds to `anytraj bench`: a section of `bench policy`, or a `bench` command of its own.

    register_latency_bench("diffusion", bench_diffusion)     # in policies/dp/__init__.py
    register_bench_command(BenchCommand("unipi", help, add_arguments, run))   # in policies/unipi/__init__.py

`anytraj bench policy` times the shared part (the track transformer and the track policy network, with the env
step) and then asks every registered latency bench for its section, so a method's latency lives in its own
folder; a method whose measurement is a report of its own (UniPi's computation table) registers a command.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any


@dataclass(frozen=True)
class BenchContext:
    """What `bench policy` measured before asking the plug-ins, and how they should measure."""

    presets: tuple[str, ...]
    repeats: int
    precisions: tuple[str, ...]
    env_ms: float  # one env step with the benchmark's cameras
    # (preset, precision) -> median ms of the track transformer on both views (a policy that runs it every frame)
    track_transformer_ms: dict[tuple[str, str], float]


@dataclass
class BenchSection:
    """A plug-in's part of the `bench policy` report."""

    lines: list[str]  # markdown, from a "### ..." heading on
    # (preset, model as the report names it) -> {precision: median ms of the step the default precision rule times}
    step_ms: dict[tuple[str, str], dict[str, float]] = field(default_factory=dict)
    rows: list[dict[str, Any]] = field(default_factory=list)  # the raw measurements


@dataclass(frozen=True)
class BenchCommand:
    """`anytraj bench <name>`: `add_arguments(parser)` declares its flags, `run(args)` returns the exit code."""

    name: str
    help: str
    add_arguments: Callable[[argparse.ArgumentParser], None]
    run: Callable[[argparse.Namespace], int]


_LATENCY: dict[str, Callable[[BenchContext], BenchSection]] = {}
_COMMANDS: dict[str, BenchCommand] = {}


def register_latency_bench(name: str, bench: Callable[[BenchContext], BenchSection]) -> None:
    if name in _LATENCY:
        raise ValueError(f"latency bench {name!r} is already registered")
    _LATENCY[name] = bench


def latency_benches() -> dict[str, Callable[[BenchContext], BenchSection]]:
    import anytraj.policies  # noqa: F401  (the plug-ins register on import)

    return dict(_LATENCY)


def register_bench_command(command: BenchCommand) -> None:
    if command.name in _COMMANDS:
        raise ValueError(f"bench command {command.name!r} is already registered")
    _COMMANDS[command.name] = command


def bench_commands() -> dict[str, BenchCommand]:
    import anytraj.policies  # noqa: F401  (the plug-ins register on import)

    return dict(_COMMANDS)


def bench_precisions(value: str | None, command: str) -> tuple[str, ...]:
    """--precisions "fp32,bf16" as a tuple; by default bf16 too only where the CPU computes it natively (emulated
    bf16 is ~10x slower than fp32: measured only when asked for)."""
    from anytraj.training.precision import cpu_has_native_bf16

    if not value:
        return ("fp32", "bf16") if cpu_has_native_bf16() else ("fp32",)
    precisions = tuple(value.split(","))
    bad = sorted(set(precisions) - {"fp32", "bf16"})
    if bad:
        raise SystemExit(f"anytraj {command}: --precisions takes fp32 and/or bf16, got {bad}")
    return precisions
