"""A native dataset (+ its track sidecar) -> a LeRobot v3.0 folder (`anytraj export-lerobot`).

The features come from every episode's metadata and the first episode's obs; then each episode, in
order, becomes rows of the current data file and one video segment per view; the segments are
joined into the video files, and the metadata (meta/episodes, tasks, info.json, stats.json) is
written last."""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from tqdm.auto import tqdm

from anytraj import __version__
from anytraj.atomic import atomic_folder
from anytraj.data.format import DEMO_ATTRS, Dataset, DatasetFormatError, Episode
from anytraj.data.tracks_sidecar import TrackSidecar, sidecar_path
from anytraj.interop.lerobot.layout import (
    ACTION,
    CODEBASE_VERSION,
    DATA_PATH,
    DEFAULT_CHUNK_SIZE,
    DEFAULT_DATA_FILE_SIZE_IN_MB,
    DEFAULT_FPS,
    DEFAULT_VIDEO_FILE_SIZE_IN_MB,
    EPISODES_PATH,
    HAS_ACTIONS,
    IMAGES,
    INFO_PATH,
    LAYOUT_VERSION,
    SIM_STATE,
    STATE,
    STATS_PATH,
    TASKS_PATH,
    TRACKS,
    TRACKS_VIS,
    VIDEO_PATH,
    arrow_schema,
    export_features,
    fail,
    jsonable,
    next_file,
    ranges,
)
from anytraj.interop.lerobot.stats import Moments, constant_dims, dataset_stats, episode_stats, stats_columns
from anytraj.interop.lerobot.tables import fixed_list, task_table
from anytraj.interop.lerobot.video import VideoConfig, encode_segment, write_video_files


@dataclass
class ExportReport:
    out: Path
    episodes: int
    frames: int
    fps: int
    views: list[str]
    track_views: list[str]
    data_files: int
    video_files: int


def export_lerobot(
    dataset: str | Path,
    out: str | Path,
    tracks: str | Path | None = None,
    with_tracks: bool = True,
    fps: int | None = None,
    robot_type: str | None = None,
    video: VideoConfig | None = None,
    chunks_size: int = DEFAULT_CHUNK_SIZE,
    data_files_size_in_mb: float = DEFAULT_DATA_FILE_SIZE_IN_MB,
    video_files_size_in_mb: float = DEFAULT_VIDEO_FILE_SIZE_IN_MB,
    overwrite: bool = False,
    progress: bool = True,
) -> ExportReport:
    """Write `dataset` (and its track sidecar: `tracks`, default the dataset's `.tracks.h5` when it
    exists; none with `with_tracks=False`) as a LeRobot v3.0 folder `out` (see the docstring of
    `anytraj.interop.lerobot`).

    The folder is written beside `out` and renamed into place when complete (anytraj.atomic)."""
    dataset, out = Path(dataset), Path(out)
    video = video or VideoConfig()
    video.check()
    if fps is not None and (not isinstance(fps, int) or isinstance(fps, bool) or fps < 1):
        raise ValueError(f"--fps must be an integer >= 1, got {fps!r}")
    if not isinstance(chunks_size, int) or chunks_size < 1:
        raise ValueError(f"chunks_size must be an integer >= 1, got {chunks_size!r}")
    if not (data_files_size_in_mb > 0 and video_files_size_in_mb > 0):
        raise ValueError("data_files_size_in_mb and video_files_size_in_mb must be > 0")
    _check_out_dir(out, overwrite)
    if tracks is not None and not with_tracks:
        raise ValueError("pass either a tracks sidecar or with_tracks=False, not both")
    with Dataset(dataset) as ds:
        if len(ds) == 0:
            raise DatasetFormatError(f"{dataset}: no episodes to export")
        sidecar_file = Path(tracks) if tracks is not None else sidecar_path(dataset)
        use_tracks = with_tracks and (tracks is not None or sidecar_file.exists())
        sidecar = TrackSidecar(sidecar_file, ds) if use_tracks else None
        try:
            fps = fps or _default_fps(ds.env_args)
            with atomic_folder(out) as tmp:
                report = _Exporter(
                    ds,
                    sidecar,
                    tmp,
                    fps,
                    robot_type,
                    video,
                    chunks_size,
                    data_files_size_in_mb,
                    video_files_size_in_mb,
                    progress,
                ).run()
        finally:
            if sidecar is not None:
                sidecar.close()
    report.out = out
    return report


def default_fps(dataset: str | Path) -> int:
    """The fps `export_lerobot` uses for `dataset` when none is given."""
    with Dataset(dataset, validate=False) as ds:
        return _default_fps(ds.env_args)


class _Exporter:
    def __init__(
        self,
        ds: Dataset,
        sidecar: TrackSidecar | None,
        root: Path,
        fps: int,
        robot_type: str | None,
        video: VideoConfig,
        chunks_size: int,
        data_mb: float,
        video_mb: float,
        progress: bool,
    ) -> None:
        self.ds, self.sidecar, self.root, self.fps, self.video = ds, sidecar, root, fps, video
        self.robot_type, self.chunks_size, self.progress = robot_type, chunks_size, progress
        self.data_bytes, self.video_bytes = data_mb * 1024**2, video_mb * 1024**2
        self._plan()

    # -- what the features are, from every episode's metadata and the first episode's obs --------
    def _plan(self) -> None:
        ds = self.ds
        first = ds.episode(ds.demo_names[0])
        self.views = first.views
        self.view_shapes = {v: first.obs[f"{v}_rgb"].shape[1:] for v in self.views}
        self.state_keys = sorted(k for k in first.obs if not k.endswith("_rgb"))
        self.state_dims = [first.obs[k].shape[1] for k in self.state_keys]
        self.action_dim: int | None = None
        self.states_width, all_states = 0, True
        for name in ds.demo_names:
            ep = ds.episode(name, keys=[])  # actions, states and sim only: no pixels
            if ep.actions is not None:
                self.action_dim = ep.actions.shape[1]
            if ep.states is None:
                all_states = False
            else:
                self.states_width = max(self.states_width, ep.states.shape[1])
        if not all_states:
            self.states_width = 0
        self.track_views: list[str] = []
        self.track_points: dict[str, int] = {}
        if self.sidecar is not None:
            self.track_views = list(self.sidecar.views)
            for view in self.track_views:
                for name in ds.demo_names:
                    n = self.sidecar.group(name, view)["tracks"].shape[1]
                    expected = self.track_points.setdefault(view, n)
                    if n != expected:
                        fail(
                            self.sidecar.path,
                            f"{name} view {view}: tracks: {n} points, but {ds.demo_names[0]} has "
                            f"{expected}; a LeRobot feature has one shape for every frame",
                        )
        self.instructions: list[str] = []
        for name in ds.demo_names:
            text = str(ds.attrs(name)["instruction"])
            if text not in self.instructions:
                self.instructions.append(text)
        self.features = export_features(
            self.view_shapes,
            self.fps,
            self.video.pix_fmt,
            list(zip(self.state_keys, self.state_dims, strict=True)),
            self.action_dim,
            self.states_width,
            self.track_points,
        )

    # -- writing ---------------------------------------------------------------------------------
    def run(self) -> ExportReport:
        ds, root = self.ds, self.root
        segments_dir = root / ".segments"
        segments_dir.mkdir(parents=True)
        rows: list[dict[str, Any]] = []  # one per episode, for meta/episodes
        segments: dict[str, list[tuple[Path, int]]] = {v: [] for v in self.views}  # view -> (file, frames)
        moments = {key: Moments(image=ft["dtype"] == "video") for key, ft in self.features.items()}
        data_writer: pq.ParquetWriter | None = None
        data_file, data_size, data_files, frames = (0, 0), 0, 0, 0
        schema = arrow_schema(self.features)
        bar = tqdm(ds.demo_names, desc="export-lerobot", unit="ep", disable=not self.progress)
        for i, name in enumerate(bar):
            ep = ds.episode(name)
            where = f"{ds.path} {name}"
            T = ep.length
            for view in self.views:
                shape = ep.obs[f"{view}_rgb"].shape[1:] if f"{view}_rgb" in ep.obs else None
                if shape != self.view_shapes[view]:
                    fail(
                        where,
                        f"obs/{view}_rgb: frames of {shape}, but {ds.demo_names[0]}'s are "
                        f"{self.view_shapes[view]}; a LeRobot video feature has one shape",
                    )
            columns, extra = self._episode_columns(i, name, ep, frames)
            table = pa.table(columns, schema=schema)
            if data_writer is not None and data_size + table.nbytes >= self.data_bytes:
                data_writer.close()
                data_writer, data_file, data_size = None, next_file(*data_file, self.chunks_size), 0
            if data_writer is None:
                path = root / DATA_PATH.format(chunk_index=data_file[0], file_index=data_file[1])
                path.parent.mkdir(parents=True, exist_ok=True)
                data_writer = pq.ParquetWriter(path, schema, compression="snappy")
                data_files += 1
            data_writer.write_table(table)
            data_size += table.nbytes

            stats: dict[str, dict[str, Any] | None] = {}
            for key, values in columns.items():
                if key in moments:
                    values = self._values(key, values)
                    moments[key].add(values)
                    stats[key] = episode_stats(values) if len(values) else None
            for view in self.views:
                frames_ = ep.obs[f"{view}_rgb"]
                seg = segments_dir / f"{view}-{i:06d}.mp4"
                encode_segment(frames_, seg, self.fps, self.video)
                segments[view].append((seg, T))
                moments[IMAGES + view].add(frames_)
                stats[IMAGES + view] = episode_stats(frames_, image=True)
            rows.append(
                {
                    "episode_index": i,
                    "tasks": [str(ep.instruction)],
                    "length": T,
                    "data/chunk_index": data_file[0],
                    "data/file_index": data_file[1],
                    "dataset_from_index": frames,
                    "dataset_to_index": frames + T,
                    "_stats": stats,
                    **extra,
                }
            )
            frames += T
        if data_writer is not None:
            data_writer.close()
        video_files = 0
        for view, segs in segments.items():
            files, locations = write_video_files(
                root, IMAGES + view, segs, self.fps, self.video_bytes, self.chunks_size
            )
            video_files += files
            for row, location in zip(rows, locations, strict=True):
                row |= location
        shutil.rmtree(segments_dir)
        self._write_meta(rows, moments, frames)
        return ExportReport(
            self.root, len(rows), frames, self.fps, self.views, self.track_views, data_files, video_files
        )

    @staticmethod
    def _values(key: str, column: pa.Array) -> np.ndarray:
        """A column as (n, D) numpy for the stats; actions: only the rows that hold actions."""
        if isinstance(column, pa.FixedSizeListArray):
            values = column.flatten().to_numpy(zero_copy_only=False).reshape(len(column), -1)
        else:
            values = column.to_numpy(zero_copy_only=False).reshape(-1, 1)
        if key == ACTION:
            values = values[np.isfinite(values).all(axis=1)]
        return values

    def _episode_columns(self, i: int, name: str, ep: Episode, start: int) -> tuple[dict[str, pa.Array], dict]:
        """The episode's data columns, and its anytraj/... columns of meta/episodes."""
        T, ds = ep.length, self.ds
        attrs = ds.attrs(name)
        cols: dict[str, pa.Array] = {}
        if self.state_keys:
            cols[STATE] = fixed_list(np.concatenate([ep.obs[k] for k in self.state_keys], axis=1).astype(np.float32))
        if self.action_dim is not None:
            actions = ep.actions if ep.actions is not None else np.full((T, self.action_dim), np.nan, np.float32)
            cols[ACTION] = fixed_list(actions.astype(np.float32))
        cols[HAS_ACTIONS] = pa.array(np.full(T, bool(ep.has_actions)))
        states_dim = 0
        if self.states_width:
            states_dim = ep.states.shape[1]
            # zero-padded, not NaN: LeRobot's tools refuse NaN; the episode's own width is anytraj/states_dim
            padded = np.zeros((T, self.states_width))
            padded[:, :states_dim] = ep.states
            cols[SIM_STATE] = fixed_list(padded)
        extra: dict[str, Any] = {
            "anytraj/demo": name,
            "anytraj/task": str(ep.task),
            "anytraj/seed": int(ep.seed),
            "anytraj/success": bool(ep.success),
            "anytraj/has_actions": bool(ep.has_actions),
            "anytraj/states_dim": states_dim if ep.states is not None else 0,
            "anytraj/states_spec": ep.states_spec,
            "anytraj/sim": json.dumps(
                {
                    "arrays": {k: jsonable(v, f"{ds.path} {name} sim/{k}") for k, v in ep.sim.items()},
                    "attrs": {k: jsonable(v, f"{ds.path} {name} sim attr {k}") for k, v in ep.sim_attrs.items()},
                }
            ),
            "anytraj/attrs": json.dumps(
                {k: jsonable(v, f"{ds.path} {name} attr {k}") for k, v in attrs.items() if k not in DEMO_ATTRS}
            ),
        }
        for view in self.track_views:
            tracks, vis = self.sidecar.tracks(name, view)  # (T, N, 2), (T, N); checked
            cols[TRACKS + view] = fixed_list(tracks.reshape(T, -1).astype(np.float32))
            cols[TRACKS_VIS + view] = fixed_list(vis.astype(bool))
            group = self.sidecar.group(name, view)
            p = f"anytraj/tracks/{view}/"
            for key in ("queries", "grid_queries", "kept"):
                extra[p + key] = group[key][()].reshape(-1).tolist() if key in group else None
            extra[p + "query_frame"] = int(group.attrs["query_frame"]) if "query_frame" in group.attrs else None
            extra[p + "fell_back"] = bool(group.attrs["fell_back"]) if "fell_back" in group.attrs else None
        cols["timestamp"] = pa.array((np.arange(T) / self.fps).astype(np.float32))
        cols["frame_index"] = pa.array(np.arange(T, dtype=np.int64))
        cols["episode_index"] = pa.array(np.full(T, i, dtype=np.int64))
        cols["index"] = pa.array(np.arange(start, start + T, dtype=np.int64))
        cols["task_index"] = pa.array(np.full(T, self.instructions.index(str(ep.instruction)), dtype=np.int64))
        return cols, extra

    def _write_meta(self, rows: list[dict], moments: dict[str, Moments], frames: int) -> None:
        ds, root = self.ds, self.root
        index = {name: i for i, name in enumerate(ds.demo_names)}
        splits = {s: [index[n] for n in ds.mask(s)] for s in ds.splits()}
        lerobot_splits = {s: ranges(v) for s, v in splits.items()}
        if "train" not in lerobot_splits:
            lerobot_splits["train"] = f"0:{len(rows)}"

        columns: dict[str, list] = {}
        for row in rows:
            row = dict(row)
            stats = row.pop("_stats")
            row["meta/episodes/chunk_index"], row["meta/episodes/file_index"] = 0, 0
            row |= stats_columns(stats, list(moments))
            for k, v in row.items():
                columns.setdefault(k, []).append(v)
        path = root / EPISODES_PATH.format(chunk_index=0, file_index=0)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.table(columns), path, compression="snappy")
        pq.write_table(task_table(self.instructions), root / TASKS_PATH)

        tracks_meta = None
        if self.sidecar is not None:
            a = self.sidecar.attrs
            text = lambda v: v.decode() if isinstance(v, bytes) else v  # noqa: E731
            tracks_meta = {
                "tracker": self.sidecar.tracker,
                "tracker_params": text(a.get("tracker_params", "{}")),
                "sampling": text(a.get("sampling", "{}")),
                "seed": int(a.get("seed", 0)),
                "views": self.track_views,
            }
        info = {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": self.robot_type,
            "total_episodes": len(rows),
            "total_frames": frames,
            "total_tasks": len(self.instructions),
            "chunks_size": self.chunks_size,
            "data_files_size_in_mb": self.data_bytes / 1024**2,
            "video_files_size_in_mb": self.video_bytes / 1024**2,
            "fps": self.fps,
            "splits": lerobot_splits,
            "data_path": DATA_PATH,
            "video_path": VIDEO_PATH if self.views else None,
            "features": self.features,
            "anytraj": {
                "layout": LAYOUT_VERSION,
                "anytraj_version": __version__,
                "source": ds.path.name,
                "env_args": ds.env_args,
                "state_layout": [[k, d] for k, d in zip(self.state_keys, self.state_dims, strict=True)],
                "views": {IMAGES + v: v for v in self.views},
                "splits": splits,
                "tracks": tracks_meta,
            },
        }
        for key in ("data_files_size_in_mb", "video_files_size_in_mb"):
            if float(info[key]).is_integer():
                info[key] = int(info[key])
        stats = dataset_stats(moments)
        info["anytraj"]["constant_dims"] = constant_dims(stats, self.features)
        _write_json(root / INFO_PATH, info)
        _write_json(root / STATS_PATH, stats)


def _default_fps(env_args: dict) -> int:
    """env_args["fps"], else the registered simulator's render_fps (gymnasium metadata), else DEFAULT_FPS."""
    if isinstance(env_args.get("fps"), int | float) and env_args["fps"] > 0:
        return round(env_args["fps"])
    name = env_args.get("env_name")
    if isinstance(name, str):
        from anytraj.envs import available_envs, env_spec

        if name in available_envs():
            fps = getattr(env_spec(name).env_cls, "metadata", {}).get("render_fps")
            if isinstance(fps, int | float) and fps > 0:
                return round(fps)
    return DEFAULT_FPS


def _check_out_dir(out: Path, overwrite: bool) -> None:
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"--out {out} is a file; a LeRobot dataset is a folder")
    if out.exists() and any(out.iterdir()) and not overwrite:
        raise FileExistsError(f"{out} exists; pass --overwrite to replace it")


def _write_json(path: Path, data: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=4, ensure_ascii=False))
