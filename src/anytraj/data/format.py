"""The native episode dataset format: one HDF5 file in the robomimic/LIBERO schema.

Layout (T frames, A action dims, S state dims)::

    data                          attrs: env_args (JSON), total, anytraj_format, anytraj_version
    data/demo_<i>                 attrs: num_samples, instruction, task, success, seed, has_actions
    data/demo_<i>/actions         (T, A) float32     absent or empty for action-free videos
    data/demo_<i>/obs/<view>_rgb  (T, H, W, 3) uint8
    data/demo_<i>/obs/<key>       (T, D) float32     proprioception
    data/demo_<i>/states          (T, S) float64     optional; attr "spec" describes the layout
    data/demo_<i>/sim/...         optional; written by the env, passed through untouched
    mask/<split>                  (N,) bytes, demo names

Files without ``anytraj_format`` (LIBERO/robomimic files as published) open as *external*
files: missing per-demo attrs get defaults and float arrays of any precision are accepted
(and returned as float32 / float64).

Write with :class:`DatasetWriter`, read with :class:`Dataset`, inspect with :func:`summarize`.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
from collections import Counter
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NoReturn

import h5py
import numpy as np

from anytraj import __version__
from anytraj.atomic import tmp_sibling

FORMAT_VERSION = 1
SUPPORTED_FORMATS = frozenset({1})

# Datasets inside sim/ (matched on their last path component) that hold one entry per frame.
PER_FRAME_SIM_KEYS = frozenset({"extrinsics"})

# sim/ attrs that, with the task, name the simulated model (and so the width of its states).
SCENE_ATTRS = ("simulator", "model_file", "robot")

# Per-demo attrs every native file must carry.
DEMO_ATTRS = ("num_samples", "instruction", "task", "success", "seed", "has_actions")

# Splits that must not share an episode (also with a common prefix, as robomimic's "20_percent_train"
# and "20_percent_valid").
DISJOINT_SPLITS = (("train", "valid"), ("train", "test"), ("valid", "test"), ("labeled", "action_free"))

_RGB = "_rgb"
_DEMO_RE = re.compile(r"demo_(0|[1-9][0-9]*)")  # no leading zeros: demo_03 would alias demo_3

# sim/ datasets (matched on their last path component) with a fixed shape: (T, 4, 4) and (3, 3).
CAMERA_SHAPES = {"extrinsics": (4, 4), "intrinsics": (3, 3)}


class DatasetFormatError(ValueError):
    """A dataset file (or an episode about to be written) does not follow the format.

    The message names the file, and where relevant the episode and key, and says what was
    expected and what was found.
    """


class DatasetKeyError(KeyError, ValueError):
    """An episode, obs key or split that the dataset does not hold (a KeyError, and a ValueError
    so that the command line reports it like any other bad input). The message names the file."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""


@dataclass(eq=False)  # arrays make field-wise == ambiguous; compare fields explicitly
class Episode:
    """One demonstration in memory.

    ``obs`` maps ``<view>_rgb`` to ``(T, H, W, 3)`` uint8 frames and every other key to
    ``(T, D)`` float32 proprioception. ``actions`` is ``(T, A)`` float32 or None; ``has_actions``
    says whether the actions are meant for training (False marks an "action-free" episode even
    when actions were recorded). ``sim`` maps paths inside the ``sim/`` group (e.g.
    ``"agentview/intrinsics"``) to arrays; ``sim_attrs`` are the attrs of that group.
    """

    obs: dict[str, np.ndarray]
    actions: np.ndarray | None
    instruction: str
    task: str
    seed: int
    success: bool
    has_actions: bool
    states: np.ndarray | None = None
    states_spec: str = ""
    sim: dict[str, np.ndarray] = field(default_factory=dict)
    sim_attrs: dict[str, Any] = field(default_factory=dict)

    @property
    def length(self) -> int:
        """Number of frames T (from the first obs key; 0 without obs)."""
        for value in self.obs.values():
            return len(value)
        return 0

    @property
    def views(self) -> list[str]:
        """Camera names, from the ``*_rgb`` obs keys, sorted."""
        return sorted(k[: -len(_RGB)] for k in self.obs if k.endswith(_RGB))


# --------------------------------------------------------------------------------------------
# Validation, shared by the writer (numpy arrays) and the reader (h5py datasets: only shapes
# and dtypes are read, except for the small float arrays that are checked for NaN/inf).
# --------------------------------------------------------------------------------------------


def _fail(where: str, msg: str) -> NoReturn:
    raise DatasetFormatError(f"{where}: {msg}")


def _check_dtype(where: str, key: str, arr: Any, dtype: type, exact: bool) -> None:
    if exact and arr.dtype != dtype:
        _fail(where, f"{key}: expected dtype {np.dtype(dtype)}, found {arr.dtype}")
    if not exact and arr.dtype.kind != "f":  # external files: any float precision will do
        _fail(where, f"{key}: expected a float dtype, found {arr.dtype}")


def _check_frames(where: str, key: str, arr: Any, T: int, t_source: str) -> None:
    if len(arr.shape) == 0 or arr.shape[0] != T:
        found = arr.shape[0] if arr.shape else "a scalar"
        _fail(where, f"{key}: length mismatch: expected {T} frames ({t_source}), found {found}")


# attr -> (accepted types, their name): h5py reads bools back as numpy.bool_, ints as numpy.int64.
_ATTR_TYPES: dict[str, tuple[tuple[type, ...], str]] = {
    "num_samples": ((int, np.integer), "an integer"),
    "seed": ((int, np.integer), "an integer"),
    "success": ((bool, np.bool_), "a bool"),
    "has_actions": ((bool, np.bool_), "a bool"),
    "instruction": ((str, bytes), "a string"),
    "task": ((str, bytes), "a string"),
}


def _check_attr(where: str, key: str, value: Any) -> None:
    """An attr must have its documented type: e.g. has_actions stored as the string "False" is refused
    (bool("False") would count the episode as labeled)."""
    kinds, name = _ATTR_TYPES[key]
    is_bool = isinstance(value, bool | np.bool_)
    if not isinstance(value, kinds) or (is_bool and bool not in kinds):
        _fail(where, f"attr '{key}': expected {name}, found {type(value).__name__} {_py(value)!r}")


def _check_int_attr(where: str, key: str, value: Any) -> int:
    """A file-level integer attr (anytraj_format, total) as int."""
    if not isinstance(value, int | np.integer) or isinstance(value, bool | np.bool_):
        _fail(where, f"attr '{key}': expected an integer, found {type(value).__name__} {_py(value)!r}")
    return int(value)


def check_stored(where: str, key: str, ds: h5py.Dataset) -> None:
    """The file must hold the data its shape claims, before anything is read: HDF5 returns fill values
    for chunks that were never written, so a small file could declare a huge episode."""
    shape, chunks = ds.shape, ds.chunks
    if not shape or 0 in shape:
        return
    if chunks is None:
        needed = math.prod(shape) * ds.dtype.itemsize
        if ds.id.get_offset() is None and ds.id.get_storage_size() < needed:  # contiguous, never written
            _fail(where, f"{key}: shape {shape} declared but its data was never written to the file")
        return
    needed = math.prod(-(-n // c) for n, c in zip(shape, chunks, strict=True))
    stored = ds.id.get_num_chunks()
    if stored < needed:
        _fail(where, f"{key}: shape {shape} declared but the file holds only {stored} of its {needed} chunks")


def _check_finite(where: str, key: str, arr: Any) -> None:
    values = np.asarray(arr[()])  # reads an h5py dataset; a view of a numpy array
    bad = ~np.isfinite(values)
    if bad.any():
        t = int(np.argwhere(bad)[0][0])
        _fail(where, f"{key}: expected finite values, found NaN/inf (first at frame {t})")


def _bad_text(value: Any) -> Any:
    """The first string in an attr value that is not valid UTF-8 (bytes, or the surrogate escapes
    h5py reads such bytes of a UTF-8 string as), else None."""
    items = value.ravel().tolist() if isinstance(value, np.ndarray) and value.dtype.kind in "OSU" else [value]
    for item in items:
        try:
            item.decode("utf-8") if isinstance(item, bytes) else item.encode("utf-8") if isinstance(item, str) else None
        except UnicodeError:
            return item
    return None


def read_attrs(where: str, obj: h5py.HLObject, prefix: str = "") -> dict[str, Any]:
    """Every attr of `obj`, refused (naming it) where it cannot be read or holds text that is not UTF-8."""
    out: dict[str, Any] = {}
    for key in obj.attrs:
        try:
            value = obj.attrs[key]
        except (OSError, TypeError, ValueError) as e:
            _fail(where, f"attr '{prefix}{key}' cannot be read ({e})")
        bad = _bad_text(value)
        if bad is not None:
            shown = bytes(bad) if isinstance(bad, bytes) else bad.encode("utf-8", "surrogateescape")
            _fail(where, f"attr '{prefix}{key}': expected UTF-8 text, found {shown!r}")
        out[key] = value
    return out


def _check_sim(where: str, T: int, t_source: str, sim: Mapping[str, Any]) -> None:
    """Camera matrices have their shape and every float array of the scene is finite (NaN extrinsics
    would project every track to NaN)."""
    for key, arr in sim.items():
        name = f"sim/{key}"
        last = key.rsplit("/", 1)[-1]
        if last in PER_FRAME_SIM_KEYS:
            _check_frames(where, name, arr, T, t_source)
        shape = CAMERA_SHAPES.get(last)
        if shape is not None:
            expected = (T, *shape) if last in PER_FRAME_SIM_KEYS else shape
            if tuple(arr.shape) != expected:
                _fail(where, f"{name}: expected shape {expected}, found {tuple(arr.shape)}")
        if arr.dtype.kind == "f":
            _check_finite(where, name, arr)


def _check_arrays(
    where: str,
    T: int,
    t_source: str,
    obs: Mapping[str, Any],
    actions: Any | None,
    states: Any | None,
    sim: Mapping[str, Any],
    has_actions: bool,
    exact: bool = True,
) -> None:
    """Check one episode's arrays; ``actions`` is None when absent or empty."""
    if T <= 0:
        _fail(where, f"empty episode: expected at least 1 frame, found {T} ({t_source})")
    if not any(k.endswith(_RGB) for k in obs):
        _fail(where, f"obs: expected at least one '<view>_rgb' key, found {sorted(obs)}")
    for key, arr in obs.items():
        name = f"obs/{key}"
        if key.endswith(_RGB):
            if arr.dtype != np.uint8:
                _fail(where, f"{name}: expected dtype uint8, found {arr.dtype}")
            if len(arr.shape) != 4 or arr.shape[3] != 3:
                _fail(where, f"{name}: expected shape (T, H, W, 3), found {tuple(arr.shape)}")
            _check_frames(where, name, arr, T, t_source)
        else:
            _check_dtype(where, name, arr, np.float32, exact)
            if len(arr.shape) != 2:
                _fail(where, f"{name}: expected shape (T, D), found {tuple(arr.shape)}")
            _check_frames(where, name, arr, T, t_source)
            _check_finite(where, name, arr)
    if actions is None:
        if has_actions:
            _fail(where, "actions: has_actions is True but actions are missing or empty")
    else:
        _check_dtype(where, "actions", actions, np.float32, exact)
        if len(actions.shape) != 2:
            _fail(where, f"actions: expected shape (T, A), found {tuple(actions.shape)}")
        _check_frames(where, "actions", actions, T, t_source)
        _check_finite(where, "actions", actions)
    if states is not None:
        _check_dtype(where, "states", states, np.float64, exact)
        if len(states.shape) != 2:
            _fail(where, f"states: expected shape (T, S), found {tuple(states.shape)}")
        _check_frames(where, "states", states, T, t_source)
        _check_finite(where, "states", states)
    _check_sim(where, T, t_source, sim)


def validate_episode(ep: Episode, where: str) -> None:
    """Raise :class:`DatasetFormatError` if ``ep`` cannot be written as a native episode.

    ``where`` prefixes the message, e.g. ``"data/mw3.h5 demo_3"``.
    """
    for key, value in [("obs", ep.obs), ("sim", ep.sim), ("sim_attrs", ep.sim_attrs)]:
        if not isinstance(value, dict):
            _fail(where, f"{key}: expected a dict, found {type(value).__name__}")
    if not ep.obs:
        _fail(where, "obs: expected at least one '<view>_rgb' key, found none")
    arrays = {f"obs/{k}": v for k, v in ep.obs.items()}
    arrays |= {"actions": ep.actions, "states": ep.states}
    arrays |= {f"sim/{k}": v for k, v in ep.sim.items()}
    for key, value in arrays.items():
        if value is not None and not isinstance(value, np.ndarray):
            _fail(where, f"{key}: expected a numpy array, found {type(value).__name__}")
    for key, value, kind, kind_name in [
        ("instruction", ep.instruction, str, "str"),
        ("task", ep.task, str, "str"),
        ("states_spec", ep.states_spec, str, "str"),
        ("seed", ep.seed, (int, np.integer), "int"),
        ("success", ep.success, (bool, np.bool_), "bool"),
        ("has_actions", ep.has_actions, (bool, np.bool_), "bool"),
    ]:
        if not isinstance(value, kind) or (kind_name == "int" and isinstance(value, bool | np.bool_)):
            _fail(where, f"{key}: expected {kind_name}, found {type(value).__name__}")
    first = next(iter(ep.obs))
    actions = ep.actions if ep.actions is not None and ep.actions.size > 0 else None
    _check_arrays(where, ep.length, f"as obs/{first}", ep.obs, actions, ep.states, ep.sim, ep.has_actions)


# --------------------------------------------------------------------------------------------
# Writer
# --------------------------------------------------------------------------------------------


class DatasetWriter:
    """Context manager. Writes to a temporary beside ``path`` (anytraj.atomic.tmp_sibling) and os.replace()s it
    into place on successful close; on an exception the temp file is removed and an existing
    file at ``path`` is left untouched.

    Images (``*_rgb``) are chunked one frame per chunk ``(1, H, W, 3)``, so that training reads
    single frames cheaply, and compressed with ``compression`` (gzip level ``compression_opts``).
    The small float arrays are stored uncompressed.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        env_args: dict,
        compression: str | None = "gzip",
        compression_opts: int | None = 4,
    ) -> None:
        self.path = Path(path)
        self.env_args = dict(env_args)
        env_json = json.dumps(self.env_args)  # fail now, not at close, on unserializable args
        self.compression = compression
        self.compression_opts = compression_opts if compression == "gzip" else None
        self._tmp = tmp_sibling(self.path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file: h5py.File | None = h5py.File(self._tmp, "w")
        self._data = self._file.create_group("data")
        self._data.attrs["env_args"] = env_json
        self._data.attrs["anytraj_format"] = FORMAT_VERSION
        self._data.attrs["anytraj_version"] = __version__
        self._lengths: dict[str, int] = {}  # demo name -> T, in order of addition

    def add(self, ep: Episode, name: str | None = None) -> str:
        """Validate ``ep`` and write it; return its name (``demo_<i>`` in order of addition)."""
        data = self._open()
        if name is None:
            i = len(self._lengths)
            while f"demo_{i}" in self._lengths:  # skip names the caller chose explicitly
                i += 1
            name = f"demo_{i}"
        if not _DEMO_RE.fullmatch(name):
            raise ValueError(f"{self.path}: demo name must look like 'demo_<int>', got {name!r}")
        if name in self._lengths:
            raise ValueError(f"{self.path}: demo {name!r} was already added")
        validate_episode(ep, f"{self.path} {name}")

        T = ep.length
        grp = data.create_group(name)
        grp.attrs["num_samples"] = T
        grp.attrs["instruction"] = ep.instruction
        grp.attrs["task"] = ep.task
        grp.attrs["success"] = bool(ep.success)
        grp.attrs["seed"] = int(ep.seed)
        grp.attrs["has_actions"] = bool(ep.has_actions)
        if ep.actions is not None and ep.actions.size > 0:  # empty actions = absent
            grp.create_dataset("actions", data=ep.actions)
        for key, arr in ep.obs.items():
            if key.endswith(_RGB):
                grp.create_dataset(
                    f"obs/{key}",
                    data=arr,
                    chunks=(1, *arr.shape[1:]),
                    compression=self.compression,
                    compression_opts=self.compression_opts,
                )
            else:
                grp.create_dataset(f"obs/{key}", data=arr)
        if ep.states is not None:
            grp.create_dataset("states", data=ep.states)
            grp["states"].attrs["spec"] = ep.states_spec
        if ep.sim or ep.sim_attrs:
            sim = grp.create_group("sim")
            for key, arr in ep.sim.items():
                sim.create_dataset(key, data=arr)  # intermediate groups are created by h5py
            for key, value in ep.sim_attrs.items():
                sim.attrs[key] = value
        self._lengths[name] = T
        return name

    def set_mask(self, split: str, names: list[str]) -> None:
        """Record a split (train, valid, labeled, ...) over demos that were already added."""
        self._open()
        unknown = [n for n in names if n not in self._lengths]
        if unknown:
            raise DatasetFormatError(f"{self.path}: mask/{split}: names demos that were not added: {unknown}")
        mask = self._file.require_group("mask")
        if split in mask:
            del mask[split]
        # Fixed-length bytes, as robomimic writes them; "S1" keeps an empty split writable.
        encoded = np.array([n.encode() for n in names], dtype=None if names else "S1")
        mask.create_dataset(split, data=encoded)

    def close(self) -> None:
        """Finish the file and move it into place. Idempotent."""
        if self._file is None:
            return
        try:
            self._data.attrs["total"] = sum(self._lengths.values())
            self._file.close()
            self._file = None
            os.replace(self._tmp, self.path)
        except BaseException:
            self.abort()
            raise

    def abort(self) -> None:
        """Discard everything written; ``path`` is left as it was."""
        if self._file is not None:
            self._file.close()
            self._file = None
        self._tmp.unlink(missing_ok=True)

    def _open(self) -> h5py.Group:
        if self._file is None:
            raise ValueError(f"{self.path}: writer is closed")
        return self._data

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


# --------------------------------------------------------------------------------------------
# Reader
# --------------------------------------------------------------------------------------------


def _py(value: Any) -> Any:
    """An HDF5 attr value as plain Python (numpy scalars -> int/float/bool, bytes -> str)."""
    if isinstance(value, bytes):
        return value.decode()
    if isinstance(value, np.generic):
        return value.item()
    return value


def _demo_sort_key(name: str) -> tuple[int, int, str]:
    m = _DEMO_RE.fullmatch(name)
    return (0, int(m.group(1)), "") if m else (1, 0, name)


def _instruction_from(info: Any) -> str:
    """LIBERO's problem_info["language_instruction"]: a string, sometimes a list of words."""
    if isinstance(info, str):
        try:
            info = json.loads(info)
        except json.JSONDecodeError:
            return ""
    text = info.get("language_instruction", "") if isinstance(info, dict) else ""
    if isinstance(text, list):
        text = " ".join(str(w) for w in text)
    return str(text).strip().strip('"')


_SCENE_PREFIX = re.compile(r"^(?:[A-Z0-9]+_)*SCENE\d+_")


def libero_task_from_filename(path: str | os.PathLike) -> tuple[str, str]:
    """(task, instruction) from a LIBERO file name `<task>_demo.hdf5`: the instruction is the task
    without LIBERO-90/10's scene prefix (e.g. `KITCHEN_SCENE3_`), underscores as spaces."""
    task = Path(path).stem.removesuffix("_demo")
    return task, _SCENE_PREFIX.sub("", task).replace("_", " ").strip()


def libero_import_hint(path: str | os.PathLike) -> str:
    """Why a LIBERO file as published cannot be trained on directly, and the command that converts it."""
    return (
        f"{path} is a LIBERO file as published (no splits or labels, frames upside down, each observation "
        f"one step after its state): convert it with `anytraj import-libero {Path(path).parent} --out "
        "DATASET.h5` first"
    )


def _disjoint_pairs(splits: Mapping[str, object]) -> list[tuple[str, str]]:
    """The pairs of DISJOINT_SPLITS present in `splits`, also under a common prefix ("20_percent_train")."""
    pairs = []
    for a, b in DISJOINT_SPLITS:
        prefixes = {""} | {s[: -len(a)] for s in splits if s.endswith(f"_{a}")}
        pairs += [(p + a, p + b) for p in sorted(prefixes) if p + a in splits and p + b in splits]
    return pairs


def hdf5_reason(error: OSError) -> str:
    """The useful part of h5py's error on open, on one line: "truncated file: eof = ..."."""
    text = " ".join(str(error).split())
    if "(" in text and text.endswith(")"):
        text = text.split("(", 1)[1][:-1]
    return text if len(text) <= 200 else text[:200] + " ..."


def _datasets_under(grp: h5py.Group) -> dict[str, h5py.Dataset]:
    """All datasets below ``grp``, keyed by their path relative to it."""
    found: dict[str, h5py.Dataset] = {}

    def visit(name: str, obj: Any) -> None:
        if isinstance(obj, h5py.Dataset):
            found[name] = obj

    grp.visititems(visit)
    return found


def check_links(path: Path, file: h5py.File) -> None:
    """Every soft and external link of `file` must resolve, and an external link only to a file inside
    `path`'s own folder: HDF5 follows one silently to any file on the machine, and reports one whose
    target is missing as a missing object."""
    folder = path.resolve().parent

    def visit(name: str, link: Any) -> str | None:
        if isinstance(link, h5py.ExternalLink):
            where = f"external link /{name} -> {link.filename}:{link.path}"
            target = Path(link.filename)
            target = (target if target.is_absolute() else folder / target).resolve()
            if not target.is_relative_to(folder):
                return f"{where}: points outside the folder {folder} of {path.name}; copy the data into the file"
            if not target.is_file():
                return f"{where}: the target file {target} does not exist"
            if file.get(name) is None:
                return f"{where}: {link.filename} holds no object {link.path}"
        if isinstance(link, h5py.SoftLink) and file.get(name) is None:
            return f"soft link /{name} -> {link.path}: no such object in the file"
        return None

    problem = file.visititems_links(visit)  # a non-None return stops the walk
    if problem is not None:
        _fail(str(path), problem)


class Dataset:
    """Read-only view; validates the whole structure on open (without loading all pixels: check
    shapes/dtypes/lengths from metadata; check NaN/inf on the float datasets actions, states and
    proprio — those are small — but NOT on the uint8 images).

    Also checked on open: attr types (e.g. has_actions a bool, not the string "False"), the same obs
    keys in every episode, splits without duplicates and disjoint where they must be (DISJOINT_SPLITS),
    and that the file stores the data every shape claims before any of it is read (a small file
    declaring a huge episode is refused instead of being read as fill values).

    The file stays open until :meth:`close` (or the end of a ``with`` block).
    """

    def __init__(self, path: str | os.PathLike, validate: bool = True) -> None:
        self.path = Path(path)
        if self.path.is_dir():
            raise DatasetFormatError(f"{self.path}: is a folder, not an HDF5 dataset file")
        try:
            self._file = h5py.File(self.path, "r")
        except FileNotFoundError:  # a missing file is not a format problem
            raise
        except OSError as e:
            raise DatasetFormatError(f"{self.path}: not a readable HDF5 file ({hdf5_reason(e)})") from e
        try:
            self._open(validate)
        except BaseException:
            self._file.close()
            raise

    def _open(self, validate: bool) -> None:
        if validate:  # before anything is followed
            check_links(self.path, self._file)
        if not isinstance(self._file.get("data"), h5py.Group):
            _fail(str(self.path), "missing group 'data'")
        self._data: h5py.Group = self._file["data"]
        attrs = read_attrs(f"{self.path} data", self._data)

        version = attrs.get("anytraj_format")
        self.format_version: int | None = None
        if version is not None:
            self.format_version = _check_int_attr(f"{self.path} data", "anytraj_format", version)
        if self.format_version is not None and self.format_version not in SUPPORTED_FORMATS:
            _fail(
                str(self.path),
                f"data: unknown anytraj_format {self.format_version}, expected one of {sorted(SUPPORTED_FORMATS)}",
            )
        self.native = self.format_version is not None

        raw_env = attrs.get("env_args")
        if raw_env is None:
            if self.native:
                _fail(str(self.path), "data: missing attr 'env_args'")
            raw_env = "{}"
        try:
            self.env_args: dict = json.loads(_py(raw_env))
        except (json.JSONDecodeError, TypeError, UnicodeDecodeError) as e:
            msg = f"{self.path}: data: attr 'env_args' is not JSON ({e})"
            raise DatasetFormatError(msg) from e
        if not isinstance(self.env_args, dict):
            found = type(self.env_args).__name__
            _fail(str(self.path), f"data: attr 'env_args': expected a JSON object, found a JSON {found}")

        # External (LIBERO) files keep the instruction once per file, not per demo; without one, the
        # file name says it (as the reference code falls back).
        self._default_instruction = _instruction_from(self.env_args.get("problem_info", {}))
        if not self._default_instruction and "problem_info" in attrs:
            self._default_instruction = _instruction_from(_py(attrs["problem_info"]))
        if not self._default_instruction and not self.native:
            self._default_instruction = libero_task_from_filename(self.path)[1]
        # A LIBERO file as published: frames upside down, observations one step after their state, no
        # splits. It opens (info, annotate), but training needs `anytraj import-libero` (interop/libero.py).
        self.libero_as_published = not self.native and ("macros_image_convention" in attrs or "problem_info" in attrs)

        self.demo_names: list[str] = sorted(self._data.keys(), key=_demo_sort_key)
        self._names = set(self.demo_names)
        if validate:
            self._validate()

    # -- validation -----------------------------------------------------------------------

    def _where(self, name: str) -> str:
        return f"{self.path} {name}"

    def _validate(self) -> None:
        action_dim, action_demo = None, ""  # every episode with actions must share A
        obs_keys, obs_demo = None, ""  # every episode must hold the same obs keys
        state_widths: dict[tuple, tuple[int, str]] = {}  # scene -> (S, first demo with it)
        for name in self.demo_names:
            where = self._where(name)
            if not _DEMO_RE.fullmatch(name):
                _fail(str(self.path), f"data/{name}: expected episode groups named demo_<int> (e.g. demo_0)")
            grp = self._data[name]
            if not isinstance(grp, h5py.Group):
                _fail(where, "expected a group, found a dataset")
            attrs = {k: v for k, v in read_attrs(where, grp).items() if k in DEMO_ATTRS}  # each attr read once
            required = DEMO_ATTRS if self.native else ("num_samples",)
            for key in required:
                if key not in attrs:
                    _fail(where, f"missing attr '{key}'")
            for key, value in attrs.items():
                _check_attr(where, key, value)
            if not isinstance(grp.get("obs"), h5py.Group):
                _fail(where, "missing group 'obs'")
            obs = dict(grp["obs"].items())
            for key, value in obs.items():
                if not isinstance(value, h5py.Dataset):
                    _fail(where, f"obs/{key}: expected a dataset, found a group")
            actions = self._actions_ds(grp)
            states = grp.get("states")
            if states is not None and not isinstance(states, h5py.Dataset):
                _fail(where, "states: expected a dataset, found a group")
            if states is not None:
                read_attrs(where, states, "states/")
            sim_group = grp.get("sim")
            sim_attrs = read_attrs(where, sim_group, "sim/") if isinstance(sim_group, h5py.Group) else {}
            sim = _datasets_under(sim_group) if isinstance(sim_group, h5py.Group) else {}
            stored = {f"obs/{k}": v for k, v in sorted(obs.items())} | {"actions": actions, "states": states}
            stored |= {f"sim/{k}": v for k, v in sim.items()}
            for key, ds in stored.items():
                if ds is not None:
                    check_stored(where, key, ds)
            has_actions = bool(attrs["has_actions"]) if self.native else actions is not None  # as _has_actions
            _check_arrays(
                where,
                int(attrs["num_samples"]),
                "num_samples",
                obs,
                actions,
                states,
                sim,
                has_actions,
                exact=self.native,
            )
            if states is not None:
                self._check_state_width(where, name, states, attrs, sim_attrs, state_widths)
            if obs_keys is None:
                obs_keys, obs_demo = set(obs), name
            elif set(obs) != obs_keys:
                missing = [f"obs/{k}" for k in sorted(obs_keys - set(obs))]
                extra = [f"obs/{k}" for k in sorted(set(obs) - obs_keys)]
                msg = f"obs keys differ from {obs_demo}'s (every episode must hold the same ones)"
                _fail(where, f"{msg}: missing {missing}, extra {extra}")
            if actions is not None:
                A = actions.shape[1]
                if action_dim is None:
                    action_dim, action_demo = A, name
                elif action_dim != A:
                    msg = f"expected {action_dim} dims (as {action_demo}), found {A}"
                    _fail(where, f"actions: {msg}")

        if self.native and "total" in self._data.attrs:
            total = _check_int_attr(f"{self.path} data", "total", self._data.attrs["total"])
            found = sum(self.length(n) for n in self.demo_names)
            if total != found:
                msg = f"attr 'total' is {total}, but num_samples sum to {found}"
                _fail(str(self.path), f"data: {msg}")

        mask = self._file.get("mask")
        if mask is not None and not isinstance(mask, h5py.Group):
            _fail(str(self.path), "mask: expected a group of splits, found a dataset")
        if mask is not None:
            members: dict[str, list[str]] = {}
            for split in mask:
                where = f"{self.path} mask/{split}"
                ds = mask[split]
                if not isinstance(ds, h5py.Dataset) or ds.ndim != 1:
                    _fail(where, "expected a 1-D dataset of demo names")
                check_stored(where, "names", ds)
                bad = _bad_text(ds[()])
                if bad is not None:
                    _fail(where, f"expected demo names (UTF-8 text), found {bytes(bad)!r}")
                names = self.mask(split)
                strange = [n for n in names if not isinstance(n, str)]
                if strange:
                    _fail(where, f"expected demo names (strings), found {type(strange[0]).__name__} {strange[0]!r}")
                unknown = [n for n in names if n not in self._names]
                if unknown:
                    _fail(where, f"names demos that do not exist: {unknown}")
                twice = sorted((n for n, k in Counter(names).items() if k > 1), key=_demo_sort_key)
                if twice:
                    _fail(where, f"names demos more than once: {twice}")
                members[split] = names
            for a, b in _disjoint_pairs(members):
                shared = sorted(set(members[a]) & set(members[b]), key=_demo_sort_key)
                if shared:
                    _fail(f"{self.path} mask/{b}", f"shares demos with mask/{a} (they must be disjoint): {shared}")

    @staticmethod
    def _check_state_width(
        where: str, name: str, states: h5py.Dataset, attrs: dict, sim_attrs: dict, seen: dict[tuple, tuple[int, str]]
    ) -> None:
        """Episodes of one scene (task, simulator, model, robot) share the width S of their simulator
        state: it is the model's state size, and a state of another width cannot be restored."""
        scene = tuple(_py(x) for x in (attrs.get("task"), *(sim_attrs.get(k) for k in SCENE_ATTRS)))
        S = states.shape[1]
        first = seen.setdefault(scene, (S, name))
        if first[0] != S:
            task = _py(attrs.get("task", ""))
            msg = f"{first[1]} of the same scene (task {task!r}) has {first[0]}; one scene has one state size"
            _fail(where, f"states: {S} columns (S), but {msg}")

    def _actions_ds(self, grp: h5py.Group) -> h5py.Dataset | None:
        """The actions dataset, or None when absent or empty (action-free video)."""
        ds = grp.get("actions")
        if ds is None or (isinstance(ds, h5py.Dataset) and ds.size == 0):
            return None
        if not isinstance(ds, h5py.Dataset):
            _fail(self._where(grp.name.rsplit("/", 1)[-1]), "actions: expected a dataset")
        return ds

    def _has_actions(self, grp: h5py.Group) -> bool:
        if self.native:
            return bool(grp.attrs["has_actions"])
        return self._actions_ds(grp) is not None

    # -- access -----------------------------------------------------------------------------

    def _group(self, name: str) -> h5py.Group:
        if name not in self._names:
            raise DatasetKeyError(f"{self.path}: no episode {name!r}")
        return self._data[name]

    def __len__(self) -> int:
        return len(self.demo_names)

    def __iter__(self) -> Iterator[str]:
        return iter(self.demo_names)

    def __contains__(self, name: object) -> bool:
        return name in self._names

    def resolve_name(self, episode: str | int) -> str:
        """An episode given as an index ("3", 3) or a demo name ("demo_3") -> its demo name."""
        name = str(episode) if str(episode).startswith("demo_") else f"demo_{episode}"
        if name not in self:
            raise ValueError(f"{self.path}: no episode {name!r}; it has {self.demo_names[0]} .. {self.demo_names[-1]}")
        return name

    def attrs(self, name: str) -> dict:
        """The episode's attrs as Python values, defaults filled in for external files."""
        grp = self._group(name)
        out = {k: _py(v) for k, v in grp.attrs.items()}
        out.setdefault("instruction", self._default_instruction)
        out.setdefault("task", "")
        out.setdefault("success", True)
        out.setdefault("seed", -1)
        out["has_actions"] = self._has_actions(grp)
        out["num_samples"] = int(out["num_samples"])
        out["success"] = bool(out["success"])
        out["seed"] = int(out["seed"])
        return out

    def length(self, name: str) -> int:
        """Number of frames T of an episode."""
        return int(self._group(name).attrs["num_samples"])

    def has_states(self, name: str) -> bool:
        """Whether the episode stores its simulator states (what the sim tracker replays)."""
        return isinstance(self._group(name).get("states"), h5py.Dataset)

    def fingerprint(self) -> str:
        """A hash of what identifies this dataset's content: its demo names, their lengths and env_args.
        A track sidecar records it, so tracks are never paired with another dataset."""
        content = {"demos": [[n, self.length(n)] for n in self.demo_names], "env_args": self.env_args}
        return hashlib.sha256(json.dumps(content, sort_keys=True, default=str).encode()).hexdigest()

    def episode(self, name: str, keys: list[str] | None = None) -> Episode:
        """Load an episode; only the obs keys in ``keys`` if given (actions/states/sim always)."""
        grp = self._group(name)
        obs_grp = grp["obs"]
        keys = list(obs_grp.keys()) if keys is None else keys
        obs = {}
        for key in keys:
            if key not in obs_grp:
                raise DatasetKeyError(f"{self._where(name)}: no obs key {key!r}, have {list(obs_grp)}")
            arr = obs_grp[key][()]
            obs[key] = arr if key.endswith(_RGB) else arr.astype(np.float32, copy=False)
        ds = self._actions_ds(grp)
        actions = None if ds is None else ds[()].astype(np.float32, copy=False)
        states, spec = None, ""
        if "states" in grp:
            states = grp["states"][()].astype(np.float64, copy=False)
            spec = str(_py(grp["states"].attrs.get("spec", "")))
        sim, sim_attrs = {}, {}
        if isinstance(grp.get("sim"), h5py.Group):
            sim = {k: ds[()] for k, ds in _datasets_under(grp["sim"]).items()}
            sim_attrs = {k: _py(v) for k, v in grp["sim"].attrs.items()}
        a = self.attrs(name)
        return Episode(
            obs=obs,
            actions=actions,
            instruction=str(a["instruction"]),
            task=str(a["task"]),
            seed=a["seed"],
            success=a["success"],
            has_actions=a["has_actions"],
            states=states,
            states_spec=spec,
            sim=sim,
            sim_attrs=sim_attrs,
        )

    def mask(self, split: str) -> list[str]:
        """Demo names of a split."""
        if split not in self.splits():
            raise DatasetKeyError(f"{self.path}: no split {split!r}, have {self.splits()}")
        return [_py(n) for n in self._file["mask"][split][()]]

    def splits(self) -> list[str]:
        """Names of the splits under mask/, sorted."""
        mask = self._file.get("mask")
        return sorted(mask.keys()) if isinstance(mask, h5py.Group) else []

    def views(self) -> list[str]:
        """Camera names present in every episode, sorted."""
        common: set[str] | None = None
        for name in self.demo_names:
            found = {k[: -len(_RGB)] for k in self._data[name]["obs"] if k.endswith(_RGB)}
            common = found if common is None else common & found
        return sorted(common or ())

    def image_size(self, views: list[str] | None = None, demos: list[str] | None = None) -> int:
        """The side S of the frames of `views` (default: all) in `demos` (default: all), from their shapes.

        The models read square frames of one size: frames of another size, or not square, are refused
        here, naming the episode and key (the format itself allows them, and `info` shows them)."""
        first: tuple[int, str] | None = None
        for name in self.demo_names if demos is None else demos:
            obs = self._group(name)["obs"]
            for view in views or self.views():
                key = f"obs/{view}_rgb"
                if f"{view}_rgb" not in obs:
                    raise DatasetKeyError(f"{self._where(name)}: no obs key {view}_rgb, have {list(obs)}")
                H, W = obs[f"{view}_rgb"].shape[1:3]
                if H != W:
                    _fail(self._where(name), f"{key}: frames are {H}x{W}, expected square frames (models read S x S)")
                if first is None:
                    first = (H, f"{name} {key}")
                elif first[0] != H:
                    msg = f"expected {first[0]}x{first[0]} as {first[1]} (models read frames of one size)"
                    _fail(self._where(name), f"{key}: frames are {H}x{W}, {msg}")
        if first is None:
            raise DatasetKeyError(f"{self.path}: no episode to read an image size from")
        return first[0]

    def close(self) -> None:
        """Close the file."""
        self._file.close()

    def __enter__(self) -> Dataset:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close()


# --------------------------------------------------------------------------------------------
# Summary
# --------------------------------------------------------------------------------------------


def _uniform(values: list) -> Any:
    """The single value if all are equal, else the sorted distinct values (a mixed dataset)."""
    distinct = sorted(set(values))
    return distinct[0] if len(distinct) == 1 else distinct


def summarize(path: str | os.PathLike) -> dict:
    """Counts and ranges of a dataset (validated on open), for ``anytraj info``.

    Keys: path, format_version, env_args, episodes, frames, labeled, action_free, tasks
    (task -> episodes / labeled / action_free / success / mean_length), views (view -> (H, W)),
    proprio (key -> D), length (min / mean / max), action_dim, action_min / action_max (per
    dim, over the labeled episodes, i.e. has_actions), splits (split -> size).
    Mixed sizes across episodes show as a sorted list instead of a single value.
    """
    with Dataset(path) as ds:
        tasks: dict[str, dict[str, Any]] = {}
        sizes: dict[str, list[tuple[int, int]]] = {}
        dims: dict[str, list[int]] = {}
        lengths: list[int] = []
        lo, hi = [], []
        for name in ds:
            a = ds.attrs(name)
            T = a["num_samples"]
            lengths.append(T)
            t = tasks.setdefault(a["task"], {"episodes": 0, "labeled": 0, "action_free": 0, "success": 0, "_T": 0})
            t["episodes"] += 1
            t["labeled" if a["has_actions"] else "action_free"] += 1
            t["success"] += int(a["success"])
            t["_T"] += T
            for key, obs in ds._data[name]["obs"].items():
                if key.endswith(_RGB):
                    sizes.setdefault(key[: -len(_RGB)], []).append(tuple(obs.shape[1:3]))
                else:
                    dims.setdefault(key, []).append(obs.shape[1])
            actions = ds._actions_ds(ds._data[name])
            if a["has_actions"] and actions is not None:
                values = actions[()]
                lo.append(values.min(axis=0))
                hi.append(values.max(axis=0))
        for t in tasks.values():
            t["mean_length"] = t.pop("_T") / t["episodes"]
        return {
            "path": str(ds.path),
            "format_version": ds.format_version,
            "env_args": ds.env_args,
            "episodes": len(ds),
            "frames": sum(lengths),
            "labeled": sum(t["labeled"] for t in tasks.values()),
            "action_free": sum(t["action_free"] for t in tasks.values()),
            "tasks": dict(sorted(tasks.items())),
            "views": {v: _uniform(s) for v, s in sorted(sizes.items())},
            "proprio": {k: _uniform(d) for k, d in sorted(dims.items())},
            "length": {
                "min": min(lengths, default=0),
                "mean": sum(lengths) / len(lengths) if lengths else 0.0,
                "max": max(lengths, default=0),
            },
            "action_dim": len(lo[0]) if lo else None,
            "action_min": np.min(lo, axis=0).tolist() if lo else None,
            "action_max": np.max(hi, axis=0).tolist() if hi else None,
            "splits": {s: len(ds.mask(s)) for s in ds.splits()},
            "libero_as_published": ds.libero_as_published,
        }


def _fmt_size(size: Any) -> str:
    if isinstance(size, list):
        return "mixed " + "/".join(_fmt_size(s) for s in size)
    if isinstance(size, tuple):
        return f"{size[0]}x{size[1]}"
    return str(size)


def format_summary(summary: dict) -> str:
    """Human-readable text of :func:`summarize`'s result, ending with a table of tasks."""
    s = summary
    version = s["format_version"]
    fmt = f"anytraj {version}" if version is not None else "external robomimic/LIBERO"
    if s.get("libero_as_published"):
        fmt = "LIBERO as published (to train on it: anytraj import-libero)"
    length = s["length"]
    lines = [
        f"dataset   {s['path']}",
        f"format    {fmt}",
        f"env_args  {json.dumps(s['env_args'])}",
        f"episodes  {s['episodes']} ({s['labeled']} labeled, {s['action_free']} action-free), {s['frames']} frames",
        f"length    min {length['min']} / mean {length['mean']:.1f} / max {length['max']}",
        "views     " + (", ".join(f"{v} {_fmt_size(x)}" for v, x in s["views"].items()) or "-"),
        "proprio   " + (", ".join(f"{k} {_fmt_size(d)}" for k, d in s["proprio"].items()) or "-"),
    ]
    if s["action_dim"] is None:
        lines.append("actions   - (no labeled episodes)")
    else:
        lo = ", ".join(f"{x:.3f}" for x in s["action_min"])
        hi = ", ".join(f"{x:.3f}" for x in s["action_max"])
        lines.append(f"actions   {s['action_dim']}-D, min [{lo}], max [{hi}]")
    splits = ", ".join(f"{k} {n}" for k, n in s["splits"].items())
    lines.append(f"splits    {splits or '-'}")
    lines.append("")

    rows = [("task", "episodes", "labeled", "action-free", "success", "mean length")]
    for task, t in s["tasks"].items():
        rows.append(
            (
                task or "(none)",
                str(t["episodes"]),
                str(t["labeled"]),
                str(t["action_free"]),
                str(t["success"]),
                f"{t['mean_length']:.1f}",
            )
        )
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    for r in rows:  # task name left-aligned, counts right-aligned
        counts = [c.rjust(w) for c, w in zip(r[1:], widths[1:], strict=True)]
        lines.append("  ".join([r[0].ljust(widths[0]), *counts]).rstrip())
    return "\n".join(lines)
