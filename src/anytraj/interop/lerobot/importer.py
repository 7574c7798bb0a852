"""A LeRobot v3.0 folder -> a native dataset (+ its track sidecar) (`anytraj import-lerobot`).

The folder is checked first (folder.py); then each episode is read from its data rows and video
frames and written, the splits set, the extra attrs restored, and the written file validated as any
reader would. The dataset and its sidecar are written to temporary files and renamed into place, so
a decode failure halfway leaves nothing behind."""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np
from tqdm.auto import tqdm

from anytraj import __version__
from anytraj.atomic import atomic_file
from anytraj.data.format import DEMO_ATTRS, Dataset, DatasetWriter, Episode
from anytraj.data.tracks_sidecar import FINGERPRINT_ATTR, TrackSidecar, sidecar_path
from anytraj.interop.lerobot.folder import LeRobotFolder, Source
from anytraj.interop.lerobot.layout import (
    ACTION,
    HAS_ACTIONS,
    SIM_STATE,
    STATE,
    TASKS_PATH,
    fail,
    from_jsonable,
    parse_ranges,
)
from anytraj.interop.lerobot.video import Frames, decode_image


@dataclass
class ImportReport:
    out: Path
    episodes: int
    frames: int
    labeled: int
    action_free: int
    views: list[str]
    tracks: Path | None
    skipped_features: list[str] = field(default_factory=list)


def import_lerobot(
    folder: str | Path,
    out: str | Path,
    tracks_out: str | Path | None = None,
    overwrite: bool = False,
    progress: bool = True,
) -> ImportReport:
    """Read the LeRobot v3.0 folder `folder` into the native dataset `out`, and its track features
    into the sidecar `tracks_out` (default: `out`'s `.tracks.h5`). See the docstring of
    `anytraj.interop.lerobot`."""
    folder, out = Path(folder), Path(out)
    tracks_out = sidecar_path(out) if tracks_out is None else Path(tracks_out)
    if out.is_dir():
        raise FileExistsError(f"--out {out} is a folder; give the dataset's file name, e.g. data/lerobot.h5")
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out} exists; pass --overwrite to replace it")
    src = LeRobotFolder(folder)  # every check that needs no decoding, before anything is written
    if src.tracks and tracks_out.exists() and not overwrite:
        raise FileExistsError(f"{tracks_out} exists; pass --overwrite to replace it")
    if src.tracks and tracks_out.resolve() == out.resolve():
        raise ValueError(f"--tracks-out {tracks_out} is the dataset itself; the sidecar must be another file")

    if not src.tracks:
        with atomic_file(out) as tmp:
            return _import(src, folder, out, tmp, None, progress)
    # The sidecar lands after the dataset (the inner write is renamed first): never a sidecar without its dataset.
    with atomic_file(tracks_out) as tmp_tracks, atomic_file(out) as tmp:
        report = _import(src, folder, out, tmp, tmp_tracks, progress)
    report.tracks = tracks_out
    return report


def _import(
    src: LeRobotFolder, folder: Path, out: Path, tmp: Path, tmp_tracks: Path | None, progress: bool
) -> ImportReport:
    names = [str(s.meta.get("anytraj/demo") or f"demo_{s.index}") for s in src.sources]
    if len(set(names)) != len(names) or not all(re.fullmatch(r"demo_\d+", n) for n in names):
        names = [f"demo_{s.index}" for s in src.sources]
    frames_reader = Frames()
    extras: dict[str, dict] = {}
    labeled = 0
    tracks_file = h5py.File(tmp_tracks, "w") if tmp_tracks is not None else None
    try:
        with DatasetWriter(tmp, env_args=_env_args(src, folder)) as writer:
            bar = tqdm(
                list(zip(src.sources, names, strict=True)), desc="import-lerobot", unit="ep", disable=not progress
            )
            for s, name in bar:
                cols = src.episode_rows(s)
                episode = _episode(src, s, cols, frames_reader)
                labeled += episode.has_actions
                writer.add(episode, name=name)
                if s.meta.get("anytraj/attrs"):
                    extras[name] = json.loads(s.meta["anytraj/attrs"])
                if tracks_file is not None:
                    _write_tracks(tracks_file, src, cols, s.meta, name, s.length)
            for split, members in _splits(src, names).items():
                writer.set_mask(split, members)
        frames_reader.close()
        if extras:
            with h5py.File(tmp, "r+") as f:
                for name, attrs in extras.items():
                    for k, v in attrs.items():
                        if k not in DEMO_ATTRS:
                            f[f"data/{name}"].attrs[k] = from_jsonable(v)
        with Dataset(tmp) as ds:  # the written file, validated as any reader would
            fingerprint = ds.fingerprint()
            frames, views = sum(ds.length(n) for n in ds.demo_names), ds.views()
            if tracks_file is not None:
                _finish_tracks(tracks_file, src, out, fingerprint)
                tracks_file.close()
                tracks_file = None
                with TrackSidecar(tmp_tracks, ds) as sidecar:
                    sidecar.check_values()
    finally:
        frames_reader.close()
        if tracks_file is not None:
            tracks_file.close()
    return ImportReport(out, len(names), frames, labeled, len(names) - labeled, views, None, list(src.skipped))


def _episode(src: LeRobotFolder, s: Source, cols: dict[str, Any], frames_reader: Frames) -> Episode:
    """One episode from its checked data columns and its video frames; the anytraj/... columns of
    meta/episodes give back what LeRobot has no feature for."""
    where = f"{s.data_file} episode {s.index}"
    T, meta = s.length, s.meta
    obs: dict[str, np.ndarray] = {}
    for key in src.cameras:
        view = src.view_of[key]
        if key in s.videos:
            file, start = s.videos[key]
            obs[f"{view}_rgb"] = frames_reader.read(key, file, start, T, src.camera_hw[key])
        else:
            images = [decode_image(v, f"{where} column {key!r}") for v in cols[key].to_pylist()]
            obs[f"{view}_rgb"] = np.stack(images).astype(np.uint8)
            if obs[f"{view}_rgb"].shape[1:3] != src.camera_hw[key]:
                fail(where, f"{key}: images of {obs[f'{view}_rgb'].shape[1:3]}, declared {src.camera_hw[key]}")
    layout = src.block.get("state_layout") if STATE in src.features else None
    for key, obs_key in src.obs_of.items():
        values = cols[key].astype(np.float32)
        if key == STATE and layout:  # back to the proprio keys it was concatenated from
            start = 0
            for k, d in layout:
                obs[str(k)] = np.ascontiguousarray(values[:, start : start + int(d)])
                start += int(d)
        else:
            obs[obs_key] = values
    actions = None
    if ACTION in cols:
        values = cols[ACTION].astype(np.float32)
        finite = np.isfinite(values).all(axis=1)
        if finite.all():
            actions = values
        elif finite.any():
            fail(
                where,
                f"column 'action': NaN in {int((~finite).sum())} of {T} frames; expected actions "
                "in every frame or none (an action-free episode)",
            )
    if HAS_ACTIONS in cols:
        flags = cols[HAS_ACTIONS][:, 0].astype(bool)
        if flags.min() != flags.max():
            fail(where, "column 'has_actions': changes within the episode; expected one value")
        has_actions = bool(flags[0])
    else:
        has_actions = bool(meta.get("anytraj/has_actions", actions is not None))
    if has_actions and actions is None:
        fail(where, "has_actions is true, but the episode holds no actions (missing or NaN)")
    states = None
    if SIM_STATE in cols and int(meta.get("anytraj/states_dim") or 0) > 0:  # drop the NaN padding
        states = np.ascontiguousarray(cols[SIM_STATE][:, : int(meta["anytraj/states_dim"])], dtype=np.float64)
    sim, sim_attrs = {}, {}
    if meta.get("anytraj/sim"):
        packed = json.loads(meta["anytraj/sim"])
        sim = {k: from_jsonable(v) for k, v in packed.get("arrays", {}).items()}
        sim_attrs = {k: from_jsonable(v) for k, v in packed.get("attrs", {}).items()}
    task_index = int(cols["task_index"][0, 0])
    if task_index not in src.tasks:
        fail(where, f"task_index {task_index} is not in {TASKS_PATH} ({sorted(src.tasks)[:10]})")
    instruction = src.tasks[task_index]
    seed = meta.get("anytraj/seed")
    return Episode(
        obs=obs,
        actions=actions,
        instruction=instruction,
        task=str(meta["anytraj/task"]) if meta.get("anytraj/task") is not None else instruction,
        seed=int(seed) if seed is not None else -1,
        success=bool(meta["anytraj/success"]) if meta.get("anytraj/success") is not None else True,
        has_actions=has_actions,
        states=states,
        states_spec=str(meta.get("anytraj/states_spec") or ""),
        sim=sim,
        sim_attrs=sim_attrs,
    )


def _env_args(src: LeRobotFolder, folder: Path) -> dict:
    """The exported env_args, else a description of the LeRobot source."""
    if isinstance(src.block.get("env_args"), dict):
        return src.block["env_args"]
    return {
        "env_name": "lerobot",
        "type": "lerobot",
        "source": folder.name,
        "robot_type": src.info.get("robot_type"),
        "fps": src.fps,
    }


def _write_tracks(f: h5py.File, src: LeRobotFolder, cols: dict, meta: dict, name: str, T: int) -> None:
    """One episode's sidecar groups, from its track columns and anytraj/tracks/<view>/... metadata."""
    for view, (key, vis_key, n) in src.tracks.items():
        g = f.create_group(f"data/{name}/{view}")
        g.create_dataset(
            "tracks", data=cols[key].astype(np.float32).reshape(T, n, 2), compression="gzip", compression_opts=4
        )
        g.create_dataset("vis", data=cols[vis_key].astype(bool), compression="gzip", compression_opts=4)
        p = f"anytraj/tracks/{view}/"
        for k, dtype, width in (("queries", np.float64, 3), ("grid_queries", np.float64, 3), ("kept", bool, 1)):
            values = meta.get(p + k)
            if values is not None:
                arr = np.asarray(values, dtype=dtype)
                g.create_dataset(k, data=arr.reshape(-1, width) if width > 1 else arr)
        if meta.get(p + "query_frame") is not None:
            g.attrs["query_frame"] = int(meta[p + "query_frame"])
        if meta.get(p + "fell_back") is not None:
            g.attrs["fell_back"] = bool(meta[p + "fell_back"])


def _finish_tracks(f: h5py.File, src: LeRobotFolder, out: Path, fingerprint: str) -> None:
    """The sidecar's attrs: the exported tracker and sampling, bound to the written dataset."""
    t = src.block.get("tracks") if isinstance(src.block.get("tracks"), dict) else {}
    f.attrs.update(
        {
            "tracker": str(t.get("tracker", "lerobot")),
            "tracker_params": str(t.get("tracker_params", "{}")),
            "sampling": str(t.get("sampling", "{}")),
            "seed": int(t.get("seed", 0)),
            "views": json.dumps(list(src.tracks)),
            "source": out.name,
            FINGERPRINT_ATTR: fingerprint,
            "anytraj_version": __version__,
        }
    )


def _splits(src: LeRobotFolder, names: list[str]) -> dict[str, list[str]]:
    """The native splits: exact from the anytraj block, else from info.json "splits" ranges."""
    n = len(names)
    exact = src.block.get("splits")
    if isinstance(exact, dict):
        out = {}
        for split, indices in exact.items():
            if not isinstance(indices, list) or not all(isinstance(i, int) and 0 <= i < n for i in indices):
                fail(src.info_path, f"anytraj.splits.{split}: expected episode indices in [0, {n}), found {indices!r}")
            out[split] = [names[i] for i in indices]
        return out
    splits = src.info.get("splits") or {}
    if not isinstance(splits, dict):
        fail(src.info_path, f"splits: expected an object of 'start:end' ranges, found {splits!r}")
    out = {str(k): [names[i] for i in parse_ranges(v, f"{src.info_path} splits.{k}", n)] for k, v in splits.items()}
    out.setdefault("train", list(names))
    return out
