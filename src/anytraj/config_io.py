"""Shared helpers: config dataclasses from JSON dicts, and atomic text writes."""

from __future__ import annotations

import dataclasses
import json
import os
import typing
from pathlib import Path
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


def write_bytes_atomic(path: str | Path, data: bytes) -> Path:
    """Write to a temporary file beside `path`, then rename it into place (a reader never sees half a file)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_bytes(data)
    tmp.replace(path)
    return path


def write_text_atomic(path: str | Path, text: str) -> Path:
    return write_bytes_atomic(path, text.encode("utf-8"))


def write_json_atomic(path: str | Path, obj: Any) -> Path:
    return write_text_atomic(path, json.dumps(obj, indent=1))
