"""Shared helper: config dataclasses from JSON dicts (atomic writes live in anytraj.atomic)."""

from __future__ import annotations

import dataclasses
import typing
from typing import Any, TypeVar

T = TypeVar("T")


def dataclass_from_dict(cls: type[T], d: dict[str, Any], check_types: bool = True) -> T:
    """Build config `cls` from a dict (e.g. a checkpoint's config.json). Unknown fields, and with
    `check_types` values of the wrong type for int/float/bool/str fields, raise ValueError."""
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - known)
    if unknown:
        raise ValueError(f"unknown {cls.__name__} field(s): {unknown}; known fields: {sorted(known)}")
    if not check_types:
        return cls(**d)
    hints = typing.get_type_hints(cls)
    values = {}
    for name, value in d.items():
        want = hints[name]
        if want in (int, float, bool, str):
            ok = isinstance(value, float | int) if want is float else isinstance(value, want)
            if isinstance(value, bool) and want is not bool:
                ok = False
            if not ok:
                raise ValueError(f"{cls.__name__}.{name} must be {want.__name__}, got {type(value).__name__} {value!r}")
            value = float(value) if want is float else value
        values[name] = value
    return cls(**values)
