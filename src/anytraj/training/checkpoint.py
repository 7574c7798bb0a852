"""Self-describing checkpoints, the model registry, and the training state for resume.

A checkpoint is a folder:

    model.safetensors   the state dict (tied tensors stored once, aliases in its metadata)
    config.json         {"model_type", "model_config", "anytraj_version", **extra}

`extra` carries whatever evaluation needs besides the weights (normalization stats, dataset
and shape metadata, the env/suite, the training config), so `load_checkpoint(dir)` rebuilds
everything from the folder alone. Loading never unpickles: weights come from safetensors,
the config from JSON, the class from the registry (never from a class name in the file).

A folder is written as a hidden temporary folder and renamed into place, so a half-written
checkpoint never exists under the real name. The training state (optimizer, schedule, RNG
states, counters) is a `torch.save` file read back with `weights_only=True`.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import safetensors
import safetensors.torch
import torch
from torch import nn

import anytraj
from anytraj.atomic import atomic_file, atomic_folder, write_text_atomic

WEIGHTS_FILE = "model.safetensors"
CONFIG_FILE = "config.json"
TRAINING_STATE_FILE = "training_state.pt"
RESERVED_KEYS = ("model_type", "model_config", "anytraj_version")


class CheckpointError(ValueError, FileNotFoundError):
    """A checkpoint folder that cannot be loaded: missing, a file, without its config.json or weights, or
    not describing a loadable model. A ValueError (bad input) and a FileNotFoundError (what was missing
    a checkpoint raised before), so that callers catching either keep working."""


# ----------------------------------------------------------------------------- registry

_REGISTRY: dict[str, tuple[type, type[nn.Module]]] = {}


def register_model(name: str, config_cls: type, model_cls: type[nn.Module]) -> None:
    """Make `model_cls(config_cls.from_dict(d))` loadable from checkpoints of type `name`.

    Registering the same (name, classes) again is a no-op (modules may be re-imported); a
    different pair under a taken name is an error.
    """
    for what in ("from_dict", "to_dict"):
        if not callable(getattr(config_cls, what, None)):
            raise TypeError(f"{config_cls.__name__} needs a {what}() method to be registered")
    known = _REGISTRY.get(name)
    if known is not None and known != (config_cls, model_cls):
        raise ValueError(f"model type {name!r} is already registered to {known[1].__name__}")
    for other, (_, cls) in _REGISTRY.items():
        if cls is model_cls and other != name:
            raise ValueError(f"{model_cls.__name__} is already registered as {other!r}")
    _REGISTRY[name] = (config_cls, model_cls)


def registered_models() -> list[str]:
    return sorted(_REGISTRY)


def unwrap_model(model: nn.Module) -> nn.Module:
    """The bare model inside DistributedDataParallel and/or torch.compile wrappers."""
    while True:
        if isinstance(model, nn.parallel.DistributedDataParallel):
            model = model.module
        elif hasattr(model, "_orig_mod"):  # torch.compile
            model = model._orig_mod
        else:
            return model


def model_type_of(model: nn.Module) -> str:
    """The registered name of a model's class; raises if it was never registered."""
    cls = type(unwrap_model(model))
    for name, (_, model_cls) in _REGISTRY.items():
        if model_cls is cls:
            return name
    raise ValueError(f"{cls.__name__} is not a registered model: call register_model(name, ConfigCls, {cls.__name__})")


def _lookup(name: str, where: Path) -> tuple[type, type[nn.Module]]:
    if name not in _REGISTRY:
        # The project's models and policies register themselves on import of their packages: fixed
        # modules, never a name taken from the file.
        for package in ("anytraj.models", "anytraj.policies"):
            importlib.import_module(package)
    if name not in _REGISTRY:
        raise CheckpointError(f"{where}: model_type {name!r} is not registered (known: {registered_models()})")
    return _REGISTRY[name]


# ----------------------------------------------------------------------------- run folders


def _stamps(folder: Path) -> dict[Path, int]:
    """Every path under `folder` with its modification time (ns)."""
    return {p: p.lstat().st_mtime_ns for p in folder.rglob("*")} if folder.is_dir() else {}


@contextmanager
def removed_on_failure(folder: str | Path) -> Iterator[Path]:
    """Run what writes into the run folder `folder`; when it fails, remove what it created there (the
    folder too, when it made it), never what was there before. A run that saved its resume checkpoint,
    or was interrupted (Ctrl-C), keeps everything: `--resume` continues it."""
    folder = Path(folder)
    made = folder  # the outermost folder this run will create (--out a/b/run when a/ is new: a/)
    while not made.parent.exists() and made.parent != made:
        made = made.parent
    existed, before = folder.exists(), _stamps(folder)
    try:
        yield folder
    except Exception:
        state = folder / "resume" / TRAINING_STATE_FILE
        saved = state.exists() and before.get(state) != state.lstat().st_mtime_ns
        if not saved:
            _remove_new(made if not existed else folder, existed, before)
        raise


def _remove_new(folder: Path, existed: bool, before: dict[Path, int]) -> None:
    if not existed:
        shutil.rmtree(folder, ignore_errors=True)
        return
    for path in sorted(set(_stamps(folder)) - set(before), key=lambda p: len(p.parts), reverse=True):
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path, ignore_errors=True)
        else:
            path.unlink(missing_ok=True)


def _write_json(path: Path, obj: dict[str, Any]) -> None:
    # allow_nan=False: config.json must stay plain JSON that any reader accepts.
    write_text_atomic(path, json.dumps(obj, indent=2, allow_nan=False, default=_to_json) + "\n")


def _to_json(obj: Any) -> Any:
    """Turn the usual metadata types (tensors, arrays, numpy scalars, paths, dataclasses) into JSON."""
    if isinstance(obj, torch.Tensor):
        return obj.detach().cpu().tolist()
    if isinstance(obj, np.ndarray | np.generic):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return dataclasses.asdict(obj)
    if isinstance(obj, tuple | set):
        return list(obj)
    raise TypeError(f"{type(obj).__name__} is not JSON serializable")


# ----------------------------------------------------------------------------- weights


def _dedupe_shared(state: dict[str, torch.Tensor]) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    """safetensors refuses tensors that share memory: store each tied tensor once.

    Exact aliases (tied weights: same storage, offset, shape, strides) become {dropped: kept}
    entries; tensors that only overlap part of a storage are copied.
    """
    tensors: dict[str, torch.Tensor] = {}
    aliases: dict[str, str] = {}
    seen: dict[tuple, str] = {}
    for name in sorted(state):
        t = state[name].detach()
        if t.numel() > 0:
            view = (t.device, t.untyped_storage().data_ptr(), t.storage_offset(), t.shape, t.stride(), t.dtype)
            if view in seen:
                aliases[name] = seen[view]
                continue
            seen[view] = name
        tensors[name] = t
    users: dict[tuple, int] = {}
    for t in tensors.values():
        if t.numel() > 0:
            key = (t.device, t.untyped_storage().data_ptr())
            users[key] = users.get(key, 0) + 1
    out = {}
    for name, t in tensors.items():
        shared = t.numel() > 0 and users[(t.device, t.untyped_storage().data_ptr())] > 1
        out[name] = (t.clone() if shared else t).contiguous().cpu()
    return out, aliases


def write_checkpoint_files(folder: Path, model: nn.Module, extra: dict[str, Any]) -> None:
    """Write model.safetensors + config.json into an existing folder (each file via temp + rename)."""
    model = unwrap_model(model)
    clash = sorted(set(extra) & set(RESERVED_KEYS))
    if clash:
        raise ValueError(f"checkpoint extra must not set {clash}: those keys describe the model")
    tensors, aliases = _dedupe_shared(model.state_dict())
    weights = folder / WEIGHTS_FILE
    # safetensors writes the metadata in hash order, which differs between two saves of one process: with one key
    # (no tied weights, so no aliases) the same weights give the same file, byte for byte.
    metadata = {"format": "pt"} | ({"aliases": json.dumps(aliases)} if aliases else {})
    with atomic_file(weights) as tmp:
        safetensors.torch.save_file(tensors, str(tmp), metadata=metadata)
    config = {
        "model_type": model_type_of(model),
        "model_config": model.config.to_dict(),
        "anytraj_version": anytraj.__version__,
        **extra,
    }
    _write_json(folder / CONFIG_FILE, config)


def save_checkpoint(directory: str | Path, model: nn.Module, extra: dict[str, Any] | None = None) -> Path:
    """Write `directory/{model.safetensors, config.json}` atomically; returns the folder."""
    directory = Path(directory)
    with atomic_folder(directory) as tmp:
        write_checkpoint_files(tmp, model, extra or {})
    return directory


def read_config(directory: str | Path) -> dict[str, Any]:
    """The parsed config.json of a checkpoint folder, checked for the keys every checkpoint has."""
    directory = Path(directory)
    check_folder(directory)
    try:
        config = json.loads((directory / CONFIG_FILE).read_text())
    except json.JSONDecodeError as e:
        raise CheckpointError(f"{directory / CONFIG_FILE} is not valid JSON: {e}") from e
    except UnicodeDecodeError as e:
        raise CheckpointError(f"{directory / CONFIG_FILE} is not UTF-8 text: {e}") from e
    if not isinstance(config, dict):
        raise CheckpointError(f"{directory / CONFIG_FILE} must hold a JSON object, got {type(config).__name__}")
    config_entry(config, directory / CONFIG_FILE, "model_type", str)
    config_entry(config, directory / CONFIG_FILE, "model_config", dict)
    return config


def check_folder(directory: str | Path) -> None:
    """Raise CheckpointError unless `directory` is a folder holding config.json and model.safetensors."""
    directory = Path(directory)
    expected = f"expected a checkpoint folder holding {CONFIG_FILE} and {WEIGHTS_FILE}"
    if directory.is_file():
        raise CheckpointError(f"{directory} is a file, {expected} (e.g. runs/tt/best)")
    if not directory.is_dir():
        raise CheckpointError(f"checkpoint folder {directory} does not exist ({expected})")
    missing = [name for name in (CONFIG_FILE, WEIGHTS_FILE) if not (directory / name).is_file()]
    if missing:
        raise CheckpointError(f"checkpoint folder {directory} has no {' and no '.join(missing)} ({expected})")


_MISSING = object()


def config_entry(config: dict[str, Any], where: str | Path, entry: str, kind: type | tuple[type, ...]) -> Any:
    """`config["a"]["b"]` for `entry="a.b"`, checked to be there and an instance of `kind`.

    Raises CheckpointError naming `where` (the config.json, or its folder) and the field, so that a
    checkpoint from another version or a hand-edited one fails with its fault named, not a KeyError.
    """
    value: Any = config
    parts = entry.split(".")
    for i, key in enumerate(parts):
        if not isinstance(value, dict):
            parent = ".".join(parts[:i])
            raise CheckpointError(f"{where}: field {parent!r} must be an object, got {type(value).__name__}")
        value = value.get(key, _MISSING)
        if value is _MISSING:
            raise CheckpointError(f"{where}: required field {'.'.join(parts[: i + 1])!r} is missing")
    # bool is an int in Python: never accept one where a number is asked for (nor the reverse).
    if not isinstance(value, kind) or (isinstance(value, bool) and bool not in _as_tuple(kind)):
        names = " or ".join(k.__name__ for k in _as_tuple(kind))
        raise CheckpointError(f"{where}: field {entry!r} must be {names}, got {type(value).__name__} {value!r:.80}")
    return value


def _as_tuple(kind: type | tuple[type, ...]) -> tuple[type, ...]:
    return kind if isinstance(kind, tuple) else (kind,)


def _check_finite(path: Path, state: dict[str, torch.Tensor]) -> None:
    """Refuse weights holding NaN or inf: a model built on them would act on garbage, silently."""
    for name in sorted(state):
        t = state[name]
        if (t.is_floating_point() or t.is_complex()) and t.numel() and not bool(torch.isfinite(t).all()):
            bad = int((~torch.isfinite(t)).sum())
            raise CheckpointError(
                f"{path}: tensor {name!r} {tuple(t.shape)} holds {bad} non-finite value(s) (NaN or inf); "
                "refusing to load it"
            )


def load_weights(directory: str | Path, model: nn.Module) -> None:
    """Load `directory/model.safetensors` into `model`, checking names, shapes and finiteness first."""
    directory = Path(directory)
    path = directory / WEIGHTS_FILE
    if not path.is_file():
        raise CheckpointError(f"checkpoint folder {directory} has no {WEIGHTS_FILE}")
    try:
        state = safetensors.torch.load_file(str(path))
        with safetensors.safe_open(str(path), framework="pt") as f:
            metadata = f.metadata() or {}
    except Exception as e:  # safetensors raises its own error type on a corrupt file
        raise CheckpointError(f"{path} cannot be read: {e}") from e
    _check_finite(path, state)
    for alias, kept in json.loads(metadata.get("aliases", "{}")).items():
        state[alias] = state[kept]

    model = unwrap_model(model)
    expected = model.state_dict()
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    shapes = [
        f"{k}: checkpoint {tuple(state[k].shape)} vs model {tuple(v.shape)}"
        for k, v in expected.items()
        if k in state and state[k].shape != v.shape
    ]
    if missing or unexpected or shapes:
        problems = []
        if missing:
            problems.append(f"missing keys {missing[:5]}{' ...' if len(missing) > 5 else ''}")
        if unexpected:
            problems.append(f"unexpected keys {unexpected[:5]}{' ...' if len(unexpected) > 5 else ''}")
        if shapes:
            problems.append(f"shape mismatches {shapes[:5]}{' ...' if len(shapes) > 5 else ''}")
        raise CheckpointError(f"{path} does not fit {type(model).__name__}: " + "; ".join(problems))
    model.load_state_dict(state, strict=True)


def load_checkpoint(
    directory: str | Path, expected_type: str | None = None, *, device: str | torch.device = "cpu"
) -> tuple[nn.Module, dict[str, Any]]:
    """Rebuild the model saved in `directory`; returns (model in eval mode on `device`, config.json).

    Raises CheckpointError (a ValueError and a FileNotFoundError) for a missing folder or file, a file
    given as the folder, another model type than `expected_type`, a model_config with unknown fields, or
    weights that do not fit the model; every message names the folder.
    """
    directory = Path(directory)
    config = read_config(directory)
    model_type = config["model_type"]
    if expected_type is not None and model_type != expected_type:
        raise CheckpointError(f"{directory} holds a {model_type!r} checkpoint, expected {expected_type!r}")
    config_cls, model_cls = _lookup(model_type, directory)
    try:
        model_config = config_cls.from_dict(config["model_config"])
    except (ValueError, TypeError) as e:
        raise CheckpointError(f"{directory / CONFIG_FILE}: model_config does not fit {config_cls.__name__}: {e}") from e
    model = model_cls(model_config)
    load_weights(directory, model)
    return model.to(device).eval(), config


# ----------------------------------------------------------------------------- training state


@dataclass
class TrainingState:
    """Where a run stands: counters, best validation loss, per-rank RNG states, loop metadata."""

    step: int = 0  # optimizer steps done
    epoch: int = 0  # the epoch in progress
    batch_in_epoch: int = 0  # global batches of that epoch already consumed
    best_metric: float | None = None  # lowest validation loss so far
    rng_states: list[dict[str, Any]] = field(default_factory=list)  # one `capture_rng_states()` per rank
    extra: dict[str, Any] = field(default_factory=dict)


def save_training_state(
    path: str | Path,
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler,
    step: int,
    epoch: int,
    batch_in_epoch: int,
    rng_states: list[dict[str, Any]],
    best_metric: float | None,
    extra: dict[str, Any] | None = None,
) -> None:
    """Atomically `torch.save` everything a resume needs besides the weights.

    Only tensors, numbers, strings, lists, tuples and dicts go in, so `load_training_state`
    can read it with `weights_only=True` (no code is unpickled).
    """
    path = Path(path)
    state = {
        "format_version": 1,
        "step": int(step),
        "epoch": int(epoch),
        "batch_in_epoch": int(batch_in_epoch),
        "best_metric": None if best_metric is None else float(best_metric),
        "rng_states": list(rng_states),
        "optimizer": optimizer.state_dict(),
        "scheduler": scheduler.state_dict(),
        "extra": dict(extra or {}),
    }
    with atomic_file(path) as tmp:
        torch.save(state, tmp)


def load_training_state(
    path: str | Path,
    optimizer: torch.optim.Optimizer | None = None,
    scheduler: torch.optim.lr_scheduler.LRScheduler | None = None,
) -> TrainingState:
    """Read a training state (weights_only) and load it into the optimizer and scheduler when given."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no training state at {path}")
    state = torch.load(path, map_location="cpu", weights_only=True)
    if optimizer is not None:
        optimizer.load_state_dict(state["optimizer"])
    if scheduler is not None:
        scheduler.load_state_dict(state["scheduler"])
    return TrainingState(
        step=state["step"],
        epoch=state["epoch"],
        batch_in_epoch=state["batch_in_epoch"],
        best_metric=state["best_metric"],
        rng_states=state["rng_states"],
        extra=state["extra"],
    )
