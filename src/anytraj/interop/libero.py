"""`anytraj import-libero`: LIBERO's demonstration files, as published, into the native format.

LIBERO ships one HDF5 file per task (`<task>_demo.hdf5`, 50 demonstrations), written by its
`scripts/create_dataset.py`. Three things in them differ from the native convention, and the
import makes each explicit:

- **Images are upside down**: the data attr `macros_image_convention` is robosuite's image
  convention, "opengl" (rows bottom to top) in the official files. Frames are flipped upright
  (vertically) for "opengl" and kept for "opencv"; a file without the attr needs
  `image_convention=` (`--image-convention`) because guessing would silently train on flipped frames.
- **Observations are one step late**: the writer steps `obs = env.step(actions[j])` and stores that
  observation next to `states[j]` (the state *before* action j). The native frame t holds the
  observation action t was chosen from, rendered at state t. With `alignment="native"` (default),
  frame t = (observation stored at j = t-1, state t, action t) for t = 1 .. T-1: the observation
  after action t-1 is the one at state t, from which action t was taken. The first action and the
  last observation are dropped (T-1 frames). `alignment="as_stored"` keeps LIBERO's pairs (T frames),
  as the reference implementation trains on them.
- **No splits, no labels**: the paper's protocol is made per task, in file order: the first
  `labeled_per_task` (10) demonstrations keep their actions for training (`labeled`), the rest are
  action-free videos (`action_free`; their actions stay stored for analysis, as Meta-World's), and the
  last `valid_fraction` of the action-free ones are held out (`valid`), the others `train` — the same
  rule as `anytraj collect`.

The instruction comes from `problem_info["language_instruction"]`, else from the file name (the
scene prefix of LIBERO-90/10 names, e.g. `KITCHEN_SCENE3_`, removed; underscores as spaces), as the
reference code falls back. Every non-image observation key (gripper_states, joint_states, ee_*,
plus `robot_states`) is kept as float32 proprio; LIBERO's flattened MuJoCo `states` are kept per
frame (float64), and each demonstration's `model_file` (the scene XML) and `init_state` go to its
`sim/` group, so that a LIBERO environment can rebuild the scene and re-render the frames.
"""

from __future__ import annotations

import json
import re
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

import h5py
import numpy as np
from tqdm.auto import tqdm

from anytraj.data.format import Dataset, DatasetFormatError, DatasetWriter, Episode, libero_task_from_filename
from anytraj.envs.libero.env import DEFAULT_VIEWS
from anytraj.envs.libero.env import ENV_NAME as LIBERO_ENV
from anytraj.envs.libero.env import STATE_SPEC_NAME as LIBERO_STATE_SPEC

LIBERO_CAMERAS = ",".join(f"{view}={camera}" for view, camera in DEFAULT_VIEWS.items())  # the env's sim/ attr

# Tasks per official suite (the files a user brings; the import checks the count when a suite is named).
LIBERO_SUITES = {"libero_spatial": 10, "libero_object": 10, "libero_goal": 10, "libero_10": 10, "libero_90": 90}
VIEWS = {"agentview_rgb": "agentview_rgb", "eye_in_hand_rgb": "eye_in_hand_rgb"}


@dataclass
class LiberoImportConfig:
    suite: str | None = None  # one of LIBERO_SUITES (recorded; checks the number of task files)
    labeled_per_task: int = 10
    valid_fraction: float = 0.1
    alignment: Literal["native", "as_stored"] = "native"
    image_convention: Literal["opengl", "opencv"] | None = None  # only for files without the attr

    def __post_init__(self) -> None:
        if self.suite is not None and self.suite not in LIBERO_SUITES:
            raise ValueError(f"unknown LIBERO suite {self.suite!r}; suites: {sorted(LIBERO_SUITES)}")
        if self.labeled_per_task < 0:
            raise ValueError(f"labeled_per_task must be >= 0, got {self.labeled_per_task}")
        if not 0.0 <= self.valid_fraction < 1.0:
            raise ValueError(f"valid_fraction must be in [0, 1), got {self.valid_fraction}")
        if self.alignment not in ("native", "as_stored"):
            raise ValueError(f"alignment must be 'native' or 'as_stored', got {self.alignment!r}")
        if self.image_convention not in (None, "opengl", "opencv"):
            raise ValueError(f"image_convention must be 'opengl' or 'opencv', got {self.image_convention!r}")


@dataclass
class TaskFile:
    """One LIBERO task file, checked: what the import needs of it."""

    path: Path
    task: str
    instruction: str
    image_convention: str
    demos: list[str]  # in file order (demo_0, demo_1, ...)
    data_attrs: dict[str, Any]
    image_size: tuple[int, int]  # (H, W) of the first demonstration's frames


def task_files(source: str | Path) -> list[Path]:
    """The task files of `source`: a folder's `*.hdf5` (sorted by name) or one file."""
    source = Path(source)
    if source.is_file():
        return [source]
    if not source.is_dir():
        raise FileNotFoundError(f"{source}: no such LIBERO folder or file")
    files = sorted(p for p in source.iterdir() if p.suffix in (".hdf5", ".h5") and p.is_file())
    if not files:
        raise FileNotFoundError(f"{source}: no .hdf5 task files (LIBERO's are named <task>_demo.hdf5)")
    return files


def _str_attr(value: Any) -> str:
    return value.decode() if isinstance(value, bytes) else str(value)


def _instruction(attrs: Any, fallback: str) -> str:
    info = attrs.get("problem_info")
    if info is None:
        return fallback
    try:
        text = json.loads(_str_attr(info)).get("language_instruction", "")
    except (json.JSONDecodeError, AttributeError):
        return fallback
    text = " ".join(map(str, text)) if isinstance(text, list) else str(text)
    return text.strip().strip('"') or fallback


def _demo_order(name: str) -> tuple[int, str]:
    m = re.fullmatch(r"demo_(\d+)", name)
    return (int(m.group(1)), "") if m else (1 << 30, name)


def check_task_file(path: Path, cfg: LiberoImportConfig) -> TaskFile:
    """Open and check one task file (keys, shapes, dtypes, lengths) without reading any pixels."""
    where = str(path)
    try:
        f = h5py.File(path, "r")
    except OSError as error:
        raise DatasetFormatError(f"{where}: not a readable HDF5 file ({' '.join(str(error).split())})") from None
    with f:
        if "data" not in f:
            raise DatasetFormatError(f"{where}: no group 'data' (a LIBERO file holds data/demo_<i>)")
        attrs = dict(f["data"].attrs)
        if "anytraj_format" in attrs:
            raise DatasetFormatError(f"{where}: already an anytraj dataset; import-libero reads LIBERO's files")
        convention = _str_attr(attrs["macros_image_convention"]) if "macros_image_convention" in attrs else None
        convention = convention or cfg.image_convention
        if convention is None:
            raise DatasetFormatError(
                f"{where}: data has no attr 'macros_image_convention' (robosuite's image "
                "convention); say which with --image-convention opengl|opencv"
            )
        if convention not in ("opengl", "opencv"):
            raise DatasetFormatError(
                f"{where}: data attr 'macros_image_convention' is {convention!r}, expected 'opengl' or 'opencv'"
            )
        demos = sorted((k for k in f["data"] if isinstance(f["data"][k], h5py.Group)), key=_demo_order)
        if not demos:
            raise DatasetFormatError(f"{where}: data holds no demonstrations")
        for demo in demos:
            _check_demo(where, demo, f["data"][demo], cfg.alignment)
        size = tuple(int(n) for n in f["data"][demos[0]]["obs/agentview_rgb"].shape[1:3])
    task, fallback = libero_task_from_filename(path)
    plain = {k: _str_attr(v) if isinstance(v, bytes | str) else v for k, v in attrs.items()}
    return TaskFile(path, task, _instruction(attrs, fallback), convention, demos, plain, size)


def _check_demo(where: str, demo: str, grp: h5py.Group, alignment: str) -> None:
    def need(key: str, ndim: int, kind: str) -> h5py.Dataset:
        if key not in grp or not isinstance(grp[key], h5py.Dataset):
            raise DatasetFormatError(f"{where} {demo}: missing dataset {key!r}")
        ds = grp[key]
        if ds.ndim != ndim or ds.dtype.kind != kind:
            raise DatasetFormatError(
                f"{where} {demo}/{key}: expected {ndim}-D {'uint8' if kind == 'u' else 'float'}, "
                f"got shape {ds.shape} {ds.dtype}"
            )
        return ds

    actions = need("actions", 2, "f")
    T = actions.shape[0]
    for key in ("states", *(f"obs/{v}" for v in VIEWS)):
        ds = need(key, 4 if key.startswith("obs/") else 2, "u" if key.startswith("obs/") else "f")
        if ds.shape[0] != T:
            raise DatasetFormatError(f"{where} {demo}/{key}: {ds.shape[0]} entries, actions has {T}")
        if key.startswith("obs/") and ds.shape[-1] != 3:
            raise DatasetFormatError(f"{where} {demo}/{key}: expected (T, H, W, 3) RGB, got {ds.shape}")
    for key, ds in grp["obs"].items():
        if key not in VIEWS and ds.ndim == 2 and ds.shape[0] != T:
            raise DatasetFormatError(f"{where} {demo}/obs/{key}: {ds.shape[0]} entries, actions has {T}")
    if alignment == "native" and T < 2:
        raise DatasetFormatError(f"{where} {demo}: {T} step(s); the native alignment needs at least 2")


def _episode(tf: TaskFile, demo: str, grp: h5py.Group, index: int, has_actions: bool, alignment: str) -> Episode:
    """One demonstration as a native episode (see the module docstring for the flip and the alignment)."""
    T = grp["actions"].shape[0]
    # native: frame t = (obs stored at t-1, state t, action t), t = 1 .. T-1
    obs_rows, step_rows = (slice(0, T - 1), slice(1, T)) if alignment == "native" else (slice(0, T), slice(0, T))
    obs: dict[str, np.ndarray] = {}
    for key in VIEWS:
        frames = grp[f"obs/{key}"][obs_rows]
        obs[key] = np.ascontiguousarray(frames[:, ::-1] if tf.image_convention == "opengl" else frames)
    proprio = {k: ds for k, ds in grp["obs"].items() if k not in VIEWS and ds.ndim == 2}
    if "robot_states" in grp and grp["robot_states"].ndim == 2:
        proprio["robot_states"] = grp["robot_states"]
    for key, ds in proprio.items():
        obs[key] = np.asarray(ds[obs_rows], dtype=np.float32)
    sim: dict[str, np.ndarray] = {}
    if "init_state" in grp.attrs:
        sim["init_state"] = np.asarray(grp.attrs["init_state"], dtype=np.float64)
    sim_attrs: dict[str, Any] = {}
    if "model_file" in grp.attrs:  # the scene XML: with the states, `annotate --tracker sim` replays the demo
        sim_attrs = {
            "model_file": _str_attr(grp.attrs["model_file"]),
            "simulator": LIBERO_ENV,
            "state_spec_name": LIBERO_STATE_SPEC,
            "cameras": LIBERO_CAMERAS,
        }
    return Episode(
        obs=obs,
        actions=np.asarray(grp["actions"][step_rows], dtype=np.float32),
        instruction=tf.instruction,
        task=tf.task,
        seed=index,
        success=True,  # LIBERO keeps successful demonstrations only
        has_actions=has_actions,
        states=np.asarray(grp["states"][step_rows], dtype=np.float64),
        states_spec=f"{LIBERO_STATE_SPEC} at the frame, before its action",
        sim=sim,
        sim_attrs=sim_attrs,
    )


def _splits(n: int, cfg: LiberoImportConfig) -> dict[str, list[int]]:
    """Per-task split of demonstrations 0..n-1 (the rule of `anytraj collect`)."""
    labeled = list(range(min(cfg.labeled_per_task, n)))
    free = list(range(len(labeled), n))
    n_valid = round(cfg.valid_fraction * len(free))
    if cfg.valid_fraction > 0 and n_valid == 0 and len(free) >= 2:
        n_valid = 1
    valid = free[len(free) - n_valid :]
    return {"labeled": labeled, "action_free": free, "valid": valid, "train": [i for i in range(n) if i not in valid]}


def import_libero(
    source: str | Path, out: str | Path, cfg: LiberoImportConfig | None = None, progress: bool = True
) -> dict[str, Any]:
    """Convert LIBERO's task files under `source` into one native dataset at `out` (written to a
    temporary file, then renamed). Every file is checked before anything is written. Returns a summary."""
    cfg = cfg or LiberoImportConfig()
    files = [check_task_file(p, cfg) for p in task_files(source)]
    if cfg.suite is not None and len(files) != LIBERO_SUITES[cfg.suite]:
        raise ValueError(f"{source}: {len(files)} task files, {cfg.suite} has {LIBERO_SUITES[cfg.suite]} tasks")
    tasks = [tf.task for tf in files]
    if len(set(tasks)) != len(tasks):
        raise ValueError(f"{source}: two files name the same task: {sorted(t for t in tasks if tasks.count(t) > 1)}")
    short = {tf.task: len(tf.demos) for tf in files if len(tf.demos) < cfg.labeled_per_task}
    if short:
        raise ValueError(f"{source}: fewer than labeled_per_task={cfg.labeled_per_task} demonstrations in {short}")
    height, width = files[0].image_size
    env_args = {
        "env_name": LIBERO_ENV,
        "type": LIBERO_ENV,
        # what `anytraj.envs.make("libero", task, **env_kwargs)` needs to evaluate policies trained on this
        "env_kwargs": {"image_size": height if height == width else [height, width], "views": dict(DEFAULT_VIEWS)},
        "suite": cfg.suite,
        "tasks": tasks,
        "image_convention": "upright",
        "import": {**asdict(cfg), "source": str(source)},
        "libero": {
            tf.task: {
                k: tf.data_attrs.get(k)
                for k in ("env_name", "env_args", "problem_info", "bddl_file_name", "macros_image_convention")
            }
            for tf in files
        },
    }
    splits: dict[str, list[str]] = {"labeled": [], "action_free": [], "train": [], "valid": []}
    total = sum(len(tf.demos) for tf in files)
    frames = 0
    with (
        DatasetWriter(out, env_args=env_args) as writer,
        tqdm(total=total, desc="import-libero", unit="ep", disable=not progress) as bar,
    ):
        for tf in files:
            parts = _splits(len(tf.demos), cfg)
            labeled = set(parts["labeled"])
            with h5py.File(tf.path, "r") as f:
                for i, demo in enumerate(tf.demos):
                    ep = _episode(tf, demo, f["data"][demo], i, i in labeled, cfg.alignment)
                    name = writer.add(ep)
                    frames += ep.length
                    for split, members in parts.items():
                        if i in members:
                            splits[split].append(name)
                    bar.update(1)
        for split, names in splits.items():
            writer.set_mask(split, names)
    with Dataset(out):  # the written file opens and validates as a native dataset
        pass
    return {
        "dataset": str(out),
        "tasks": len(files),
        "episodes": total,
        "frames": frames,
        "splits": {k: len(v) for k, v in splits.items()},
        "alignment": cfg.alignment,
        "flipped": sorted({tf.task for tf in files if tf.image_convention == "opengl"}),
    }
