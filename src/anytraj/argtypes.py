"""Argument types of the command line, and the command as typed: below every layer, so that a plug-in declaring a
command of its own (`anytraj.policies.bench_hooks.BenchCommand`) validates its flags as the built-in commands do.
"""

from __future__ import annotations

import argparse
import math
import sys
from typing import Any

# Argument types: argparse turns their ArgumentTypeError into "argument --flag: <message>", exit 2.


def _number(text: str, kind: type) -> Any:
    try:
        value = kind(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected {'an integer' if kind is int else 'a number'}, got {text!r}"
        ) from None
    if kind is float and not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value


def positive_int(text: str) -> int:
    """An integer >= 1 (counts, sizes, horizons, worker counts)."""
    value = _number(text, int)
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}")
    return value


def positive_int_list(text: str) -> tuple[int, ...]:
    """`2,10` -> (2, 10): integers >= 1, each once."""
    values = tuple(positive_int(part.strip()) for part in text.split(","))
    if len(set(values)) != len(values):
        raise argparse.ArgumentTypeError(f"expected each value once, got {text!r}")
    return values


def non_negative_int(text: str) -> int:
    """An integer >= 0 (seeds, optional counts)."""
    value = _number(text, int)
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text!r}")
    return value


def positive_float(text: str) -> float:
    """A finite number > 0 (learning rates)."""
    value = _number(text, float)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text!r}")
    return value


def non_negative_float(text: str) -> float:
    """A finite number >= 0 (thresholds, noise scales, warm-up lengths)."""
    value = _number(text, float)
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {text!r}")
    return value


def fraction(text: str) -> float:
    """A number in [0, 1)."""
    value = _number(text, float)
    if not 0 <= value < 1:
        raise argparse.ArgumentTypeError(f"expected a number in [0, 1), got {text!r}")
    return value


def command_line(argv: list[str] | None = None) -> str:
    """The command as typed (`argv`, default sys.argv), for the reports that record how they were made."""
    return " ".join(["anytraj", *(sys.argv[1:] if argv is None else argv)])
