"""What a served policy reads, and the check every incoming observation passes before it acts.

The spec comes from the checkpoint: one `<view>_rgb` image `(S, S, 3)` uint8 per trained view (S =
the model's image size) and one float32 vector per proprio key. A key's width comes from the
training dataset when its file is still there, else from the model's proprio width when there is
one key only; otherwise the key's shape is `[null]` and the check bounds the concatenated width.
Images must be uint8 exactly (a float image in [0, 1] would be silently wrong); proprio may come in
any float dtype (it is cast to float32, as the policy does) and must be finite.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np


class ObservationError(ValueError):
    """An observation the policy cannot read: names the key and what was expected there."""

    def __init__(self, message: str, key: str | None = None, expected: dict | None = None, got: dict | None = None):
        super().__init__(message)
        self.key, self.expected, self.got = key, expected, got


@dataclass(frozen=True)
class ArraySpec:
    shape: tuple[int | None, ...]  # None: any length
    dtype: str  # "uint8" (exact) or "float32" (any float dtype, cast)

    def to_dict(self) -> dict[str, Any]:
        return {"shape": list(self.shape), "dtype": self.dtype}

    def describe(self) -> str:
        dims = ", ".join("any" if d is None else str(d) for d in self.shape)
        return f"{self.dtype} array of shape ({dims}{',' if len(self.shape) == 1 else ''})"


def _got(value: Any) -> dict[str, Any]:
    if isinstance(value, np.ndarray):
        return {"shape": list(value.shape), "dtype": str(value.dtype)}
    return {"type": type(value).__name__}


@dataclass(frozen=True)
class ObservationSpec:
    arrays: dict[str, ArraySpec]  # key -> what it must hold
    proprio_keys: tuple[str, ...]
    proprio_dim: int  # the concatenated proprio width the policy reads

    @classmethod
    def build(
        cls,
        views: list[str],
        image_size: int | None,
        proprio_keys: tuple[str, ...],
        proprio_dim: int,
        dataset: str | Path | None = None,
    ) -> ObservationSpec:
        arrays = {f"{v}_rgb": ArraySpec((image_size, image_size, 3), "uint8") for v in views}
        widths = _dataset_widths(dataset, proprio_keys)
        if widths is None or sum(widths.values()) != proprio_dim:
            widths = {proprio_keys[0]: proprio_dim} if len(proprio_keys) == 1 else dict.fromkeys(proprio_keys)
        arrays.update({k: ArraySpec((widths[k],), "float32") for k in proprio_keys})
        return cls(arrays, tuple(proprio_keys), int(proprio_dim))

    @classmethod
    def of_policy(cls, policy: Any) -> ObservationSpec:
        """The spec of a loaded `anytraj.policies.Policy`, from its config and config.json."""
        meta = policy.meta
        size = getattr(getattr(policy, "config", None), "image_size", None)
        if not isinstance(size, int):
            size = meta.get("env", {}).get("env_kwargs", {}).get("image_size")
        dataset = meta.get("dataset", {}).get("path") if isinstance(meta.get("dataset"), dict) else None
        return cls.build(
            list(policy.views),
            size if isinstance(size, int) else None,
            tuple(policy.runtime["proprio_keys"]),
            int(policy.proprio_norm.mean.size),
            dataset,
        )

    def to_dict(self) -> dict[str, dict[str, Any]]:
        return {key: spec.to_dict() for key, spec in self.arrays.items()}

    def check(self, obs: Any) -> dict[str, np.ndarray]:
        """The keys the policy reads, checked (proprio cast to float32); raises ObservationError."""
        if not isinstance(obs, dict):
            raise ObservationError(f"the observation must be a map of key -> array, got {type(obs).__name__}")
        checked = {}
        for key, spec in self.arrays.items():
            expected = spec.to_dict()
            if key not in obs:
                raise ObservationError(f"observation lacks {key!r}: expected a {spec.describe()}", key, expected)
            value = obs[key]
            if not isinstance(value, np.ndarray):
                raise ObservationError(
                    f"{key!r}: expected a {spec.describe()} (an ndarray map of the codec), got {type(value).__name__}",
                    key,
                    expected,
                    _got(value),
                )
            kind_ok = value.dtype == np.uint8 if spec.dtype == "uint8" else value.dtype.kind == "f"
            shape_ok = value.ndim == len(spec.shape) and all(
                d is None or d == n for d, n in zip(spec.shape, value.shape, strict=True)
            )
            if not (kind_ok and shape_ok):
                what = "dtype" if not kind_ok else "shape"
                raise ObservationError(
                    f"{key!r}: wrong {what}: expected a {spec.describe()}, got {value.dtype} "
                    f"of shape {tuple(value.shape)}",
                    key,
                    expected,
                    _got(value),
                )
            if spec.dtype == "float32":
                value = value.astype(np.float32, copy=False)
                if not np.isfinite(value).all():
                    raise ObservationError(f"{key!r}: holds NaN or infinite values", key, expected, _got(value))
            checked[key] = value
        width = sum(checked[k].shape[0] for k in self.proprio_keys)
        if width != self.proprio_dim:
            raise ObservationError(
                f"proprio keys {list(self.proprio_keys)} hold {width} values together, the policy "
                f"reads {self.proprio_dim}",
                self.proprio_keys[0],
                {"proprio_dim": self.proprio_dim},
                {"proprio_dim": width},
            )
        return checked


def _dataset_widths(dataset: str | Path | None, keys: tuple[str, ...]) -> dict[str, int] | None:
    """Each proprio key's width in the training dataset's first episode; None when unreadable."""
    if not dataset or not Path(dataset).is_file():
        return None
    import h5py

    try:
        with h5py.File(dataset, "r") as f:
            demo = next(iter(f["data"].values()))
            shapes = {k: demo["obs"][k].shape for k in keys}
    except (OSError, KeyError, StopIteration, AttributeError):
        return None
    if not all(len(s) == 2 for s in shapes.values()):
        return None
    return {k: int(s[1]) for k, s in shapes.items()}
