"""LeRobot v3.0 dataset folders <-> the native HDF5 format (`anytraj export-lerobot` / `import-lerobot`).

Written from LeRobot's specification (codebase_version "v3.0"; lerobot itself is not needed)::

    DIR/meta/info.json                        codebase_version, robot_type, fps, features, data_path, video_path,
                                              chunks_size, data_files_size_in_mb, video_files_size_in_mb,
                                              total_episodes, total_frames, total_tasks, splits (+ "anytraj")
    DIR/meta/stats.json                       per feature: min, max, mean, std, count
    DIR/meta/tasks.parquet                    one row per instruction: task_index; the index is the text
    DIR/meta/episodes/chunk-000/file-000.parquet
                                              one row per episode: episode_index, tasks, length, data/chunk_index,
                                              data/file_index, dataset_from_index, dataset_to_index,
                                              videos/<key>/{chunk_index, file_index, from_timestamp, to_timestamp},
                                              stats/<key>/<stat>, meta/episodes/{chunk_index, file_index}, anytraj/...
    DIR/data/chunk-XXX/file-YYY.parquet       one row per frame, several episodes per file
    DIR/videos/<key>/chunk-XXX/file-YYY.mp4   several episodes one after the other; an episode is the frames
                                              [from_timestamp, to_timestamp) x fps of its file

A new data or video file is started when the current one would pass data_files_size_in_mb /
video_files_size_in_mb (LeRobot's 100 / 500 MB by default), a new chunk every chunks_size files.

Features, per frame (N tracked points per view):

    observation.images.<view>      video (H, W, 3)  obs/<view>_rgb, H.264 (see VideoConfig)
    observation.state              float32 (D,)     every proprio obs key, concatenated in sorted key order
                                                    (names "<key>.<i>"; the split is info["anytraj"]["state_layout"])
    action                         float32 (A,)     NaN rows for an episode that recorded no actions;
                                                    absent when no episode has any
    has_actions                    bool (1,)        the episode's has_actions (False: an action-free video)
    sim_state                      float64 (S,)     simulator states, when every episode has them; NaN-padded
                                                    to the widest episode (its own width: anytraj/states_dim)
    observation.tracks.<view>      float32 (2N,)    the sidecar's tracks (N, 2) flattened: x0, y0, x1, y1, ...
    observation.tracks_vis.<view>  bool (N,)        the sidecar's visibility
    timestamp, frame_index, episode_index, index, task_index    as LeRobot writes them

Action-free episodes keep what they recorded: `has_actions` is a feature (and the episode's
`anytraj/has_actions` column), an episode without actions has NaN actions, and the native splits
(`labeled`, `action_free`, `train`, `valid`, ...) are in info.json "splits". LeRobot writes a split
as a "start:end" range of episode indices; a split that is not one range is written as several,
comma-joined ("0:2,5:7"), and "train" ("0:N") is added when the dataset has none. The exact
splits (order included) are lists of episode indices in info["anytraj"]["splits"], which import
reads back.

What only anytraj reads is kept under "anytraj" in info.json (env_args, state_layout, views, the
tracker and its parameters, the exact splits) and in `anytraj/...` columns of meta/episodes (demo
name, task, seed, success, has_actions, states_spec, states_dim, the sim/ group and other episode
attrs as JSON, and per view the track sampling: queries, grid_queries, kept, query_frame,
fell_back). HDF5 -> LeRobot -> HDF5 gives back the same dataset and sidecar: every array but the
frames exactly, the frames within the codec's loss (measured by tests/test_lerobot.py on 64 px
Meta-World frames: the default yuv420p crf 15 gives a mean absolute error of 3.7 / 4.2 gray levels,
PSNR 31 / 27 dB (agentview / eye_in_hand), a few pixels at saturated coloured edges far off, where
4:2:0 chroma subsampling loses most; yuv444p crf 0 is within 2 gray levels everywhere).

Import reads any LeRobot v3.0 folder. Without the "anytraj" block: cameras are the video (or
image) features, `observation.state` becomes obs/state and other 1-D numeric `observation.*`
features obs/<name>; an episode without actions (no `action` feature, or NaN actions) is
action-free; the instruction is the episode's task; info.json splits become the native splits
("train" is every episode when they name none). Other features (reward, done, ...) are skipped
and listed in the report. Before anything is written, import checks info.json (present,
codebase_version, fps, features), tasks.parquet, the episodes metadata, every data parquet file
(columns, list sizes against the declared shapes, rows per episode) and every video file
(present, frame size, duration); a decode failure later still leaves nothing behind: the dataset
and its sidecar are written to temporary files and renamed into place.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NoReturn

import h5py
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
from tqdm.auto import tqdm

from anytraj import __version__
from anytraj.data.format import DEMO_ATTRS, Dataset, DatasetFormatError, DatasetWriter, Episode
from anytraj.data.tracks_sidecar import FINGERPRINT_ATTR, TrackSidecar, sidecar_path

CODEBASE_VERSION = "v3.0"
LAYOUT_VERSION = 1  # info["anytraj"]["layout"]: this module's use of the format

DEFAULT_CHUNK_SIZE = 1000  # files per chunk folder
DEFAULT_DATA_FILE_SIZE_IN_MB = 100
DEFAULT_VIDEO_FILE_SIZE_IN_MB = 500
DEFAULT_FPS = 10  # when neither --fps, env_args["fps"] nor the simulator's render_fps says

INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
EPISODES_DIR = "meta/episodes"
CHUNK_FILE_PATTERN = "chunk-{chunk_index:03d}/file-{file_index:03d}"
EPISODES_PATH = EPISODES_DIR + "/" + CHUNK_FILE_PATTERN + ".parquet"
DATA_PATH = "data/" + CHUNK_FILE_PATTERN + ".parquet"
VIDEO_PATH = "videos/{video_key}/" + CHUNK_FILE_PATTERN + ".mp4"

STATE = "observation.state"
ACTION = "action"
HAS_ACTIONS = "has_actions"
SIM_STATE = "sim_state"
IMAGES = "observation.images."
TRACKS = "observation.tracks."
TRACKS_VIS = "observation.tracks_vis."
INDEX_FEATURES: dict[str, dict[str, Any]] = {  # LeRobot's DEFAULT_FEATURES
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}
_PIX_FMTS = ("yuv420p", "yuv444p")


@dataclass
class VideoConfig:
    """How camera frames are encoded: H.264 (libx264), which LeRobot's decoders read.

    crf: 0 (lossless in YUV) .. 51; pix_fmt: "yuv420p" (plays everywhere, LeRobot's default; halves
    the chroma resolution) or "yuv444p" (full chroma: with crf 0, frames within 2 gray levels);
    gop: keyframe interval, 2 as LeRobot (random access to any frame is cheap). B-frames are off
    so that episodes concatenate by stream copy.
    """

    crf: int = 15
    pix_fmt: str = "yuv420p"
    gop: int = 2

    def check(self) -> None:
        if not isinstance(self.crf, int) or isinstance(self.crf, bool) or not 0 <= self.crf <= 51:
            raise ValueError(f"video crf must be an integer in [0, 51], got {self.crf!r}")
        if self.pix_fmt not in _PIX_FMTS:
            raise ValueError(f"video pix_fmt must be one of {list(_PIX_FMTS)}, got {self.pix_fmt!r}")
        if not isinstance(self.gop, int) or isinstance(self.gop, bool) or self.gop < 1:
            raise ValueError(f"video gop must be an integer >= 1, got {self.gop!r}")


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


# --------------------------------------------------------------------------------------------
# Shared helpers
# --------------------------------------------------------------------------------------------


def _fail(where: str | Path, msg: str) -> NoReturn:
    raise DatasetFormatError(f"{where}: {msg}")


def _next_file(chunk: int, file: int, chunks_size: int) -> tuple[int, int]:
    """The (chunk, file) after this one: a new chunk every chunks_size files."""
    return (chunk + 1, 0) if file == chunks_size - 1 else (chunk, file + 1)


def _ranges(indices: list[int]) -> str:
    """[0, 1, 2, 5, 6] -> "0:3,5:7" (LeRobot's "start:end" episode ranges, end excluded)."""
    out, values = [], sorted(set(indices))
    i = 0
    while i < len(values):
        j = i
        while j + 1 < len(values) and values[j + 1] == values[j] + 1:
            j += 1
        out.append(f"{values[i]}:{values[j] + 1}")
        i = j + 1
    return ",".join(out)


def _parse_ranges(text: Any, where: str, n: int) -> list[int]:
    """ "0:3,5:7" -> [0, 1, 2, 5, 6], each range within [0, n]."""
    if not isinstance(text, str):
        _fail(where, f"expected a string of 'start:end' episode ranges, found {text!r}")
    indices: list[int] = []
    for part in filter(None, (p.strip() for p in text.split(","))):
        m = re.fullmatch(r"(\d+):(\d+)", part)
        if not m or not int(m.group(1)) <= int(m.group(2)) <= n:
            _fail(where, f"expected 'start:end' episode ranges within 0:{n}, found {text!r}")
        indices += range(int(m.group(1)), int(m.group(2)))
    return indices


def _jsonable(value: Any, where: str) -> Any:
    """An attr or array as JSON: arrays (and numpy scalars) tagged with their dtype and shape, exact
    (Python writes floats with as many digits as round-trip)."""
    if isinstance(value, np.ndarray):
        if value.dtype.kind not in "biuf":
            raise ValueError(f"{where}: arrays of dtype {value.dtype} cannot be exported (numbers or bools only)")
        return {"__ndarray__": value.dtype.str, "shape": list(value.shape), "data": value.reshape(-1).tolist()}
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, bytes):
        return value.decode()
    if value is None or isinstance(value, str | int | float | bool):
        return value
    if isinstance(value, list | tuple):
        return [_jsonable(v, where) for v in value]
    raise ValueError(f"{where}: a {type(value).__name__} cannot be exported as JSON")


def _from_jsonable(value: Any) -> Any:
    if isinstance(value, dict) and "__ndarray__" in value:
        return np.array(value["data"], dtype=np.dtype(value["__ndarray__"])).reshape(value["shape"])
    if isinstance(value, list):
        return np.array(value)
    return value


def _stats(values: np.ndarray, image: bool = False) -> dict[str, Any]:
    """LeRobot's per-feature stats of (n, ...) values: min, max, mean, std over frames, count.
    Images: per channel, in [0, 1], shape (3, 1, 1)."""
    if image:  # (n, H, W, 3) uint8
        moments = _Moments(image=True)
        moments.add(values)
        return moments.result()
    v = values.astype(np.float64)
    return {
        "min": values.min(axis=0).tolist(),
        "max": values.max(axis=0).tolist(),
        "mean": v.mean(axis=0).tolist(),
        "std": v.std(axis=0).tolist(),
        "count": [len(values)],
    }


class _Moments:
    """Dataset-wide stats, accumulated episode by episode (the same numbers as over all frames at once)."""

    def __init__(self, image: bool = False) -> None:
        self.image = image
        self.frames = 0  # LeRobot's count: frames
        self.n = 0  # values averaged per component (images: every pixel of every frame)
        self.sum = self.sumsq = self.min = self.max = None

    def add(self, values: np.ndarray) -> None:
        step = 32 if self.image else max(len(values), 1)  # frames at a time: a float64 copy of 32 frames at most
        for start in range(0, len(values), step):
            self._add(values[start : start + step])

    def _add(self, values: np.ndarray) -> None:
        axes = (0, 1, 2) if self.image else 0
        v = values.astype(np.float64)
        s, sq = v.sum(axis=axes), (v * v).sum(axis=axes)
        lo, hi = values.min(axis=axes), values.max(axis=axes)
        if self.sum is None:
            self.sum, self.sumsq, self.min, self.max = s, sq, lo, hi
        else:
            self.sum, self.sumsq = self.sum + s, self.sumsq + sq
            self.min, self.max = np.minimum(self.min, lo), np.maximum(self.max, hi)
        self.frames += len(values)
        self.n += int(np.prod(values.shape[:3])) if self.image else len(values)

    def result(self) -> dict[str, Any] | None:
        if self.sum is None:
            return None
        mean = self.sum / self.n
        std = np.sqrt(np.maximum(self.sumsq / self.n - mean * mean, 0.0))
        if self.image:
            return {
                k: _channels(v) for k, v in (("min", self.min), ("max", self.max), ("mean", mean), ("std", std))
            } | {"count": [self.frames]}
        return {
            "min": self.min.tolist(),
            "max": self.max.tolist(),
            "mean": mean.tolist(),
            "std": std.tolist(),
            "count": [self.frames],
        }


def _channels(values: np.ndarray) -> list:
    """Per-channel image stats as LeRobot stores them: in [0, 1], shape (3, 1, 1)."""
    return (np.asarray(values, dtype=np.float64) / 255.0).reshape(3, 1, 1).tolist()


def _fixed_list(values: np.ndarray) -> pa.Array:
    """(n, D) -> a fixed-size list column (what LeRobot's `Sequence(length=D)` features are)."""
    return pa.FixedSizeListArray.from_arrays(pa.array(np.ascontiguousarray(values).reshape(-1)), values.shape[1])


def _task_table(tasks: list[str]) -> pa.Table:
    """meta/tasks.parquet as LeRobot writes it (a pandas frame: task_index, indexed by the task text),
    with the pandas metadata that makes `pd.read_parquet` give back that index."""
    pandas_meta = {
        "index_columns": ["__index_level_0__"],
        "column_indexes": [
            {
                "name": None,
                "field_name": None,
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": {"encoding": "UTF-8"},
            }
        ],
        "columns": [
            {
                "name": "task_index",
                "field_name": "task_index",
                "pandas_type": "int64",
                "numpy_type": "int64",
                "metadata": None,
            },
            {
                "name": None,
                "field_name": "__index_level_0__",
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": None,
            },
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.3",
    }
    table = pa.table(
        {"task_index": pa.array(range(len(tasks)), pa.int64()), "__index_level_0__": pa.array(tasks, pa.string())}
    )
    return table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})


def _write_json(path: Path, data: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=4, ensure_ascii=False))


# --------------------------------------------------------------------------------------------
# Video: one mp4 segment per episode, concatenated (stream copy) into the files
# --------------------------------------------------------------------------------------------


def _ffmpeg() -> str:
    import imageio_ffmpeg

    return imageio_ffmpeg.get_ffmpeg_exe()


def _encode_segment(frames: np.ndarray, path: Path, fps: int, video: VideoConfig) -> None:
    """(T, H, W, 3) uint8 -> an H.264 mp4; odd sizes padded by one edge pixel for yuv420p (import crops)."""
    import imageio.v2 as imageio

    writer = imageio.get_writer(
        path,
        format="FFMPEG",
        mode="I",
        fps=fps,
        codec="libx264",
        pixelformat=video.pix_fmt,
        quality=None,
        macro_block_size=1,
        ffmpeg_log_level="error",
        output_params=["-crf", str(video.crf), "-g", str(video.gop), "-bf", "0"],
    )
    try:
        for frame in frames:
            if video.pix_fmt == "yuv420p":
                frame = np.pad(frame, ((0, frame.shape[0] % 2), (0, frame.shape[1] % 2), (0, 0)), mode="edge")
            writer.append_data(frame)
    finally:
        writer.close()


def _concat(segments: list[Path], out: Path) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    if len(segments) == 1:
        os.replace(segments[0], out)
        return
    listing = out.with_name(out.name + ".txt")
    listing.write_text("".join(f"file '{p.resolve()}'\n" for p in segments))
    cmd = [
        _ffmpeg(),
        "-y",
        "-loglevel",
        "error",
        "-f",
        "concat",
        "-safe",
        "0",
        "-i",
        str(listing),
        "-c",
        "copy",
        str(out),
    ]
    done = subprocess.run(cmd, capture_output=True, text=True)
    listing.unlink()
    if done.returncode != 0:
        raise RuntimeError(f"{out}: ffmpeg could not concatenate {len(segments)} episodes: {done.stderr.strip()}")


# --------------------------------------------------------------------------------------------
# Export
# --------------------------------------------------------------------------------------------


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


def _replace_dir(tmp: Path, out: Path) -> None:
    """Move the finished folder into place; an old one is removed only once the new one is complete."""
    old = out.with_name(f"{out.name}.old-{os.getpid()}")
    if out.exists():
        os.replace(out, old)
    os.replace(tmp, out)
    shutil.rmtree(old, ignore_errors=True)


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
    exists; none with `with_tracks=False`) as a LeRobot v3.0 folder `out` (module docstring).

    The folder is written to `<out>.tmp-<pid>` and renamed into place when complete."""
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
            tmp = out.with_name(f"{out.name}.tmp-{os.getpid()}")
            shutil.rmtree(tmp, ignore_errors=True)
            try:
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
                _replace_dir(tmp, out)
            except BaseException:
                shutil.rmtree(tmp, ignore_errors=True)
                raise
        finally:
            if sidecar is not None:
                sidecar.close()
    report.out = out
    return report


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
                        _fail(
                            self.sidecar.path,
                            f"{name} view {view}: tracks: {n} points, but {ds.demo_names[0]} has "
                            f"{expected}; a LeRobot feature has one shape for every frame",
                        )
        self.instructions: list[str] = []
        for name in ds.demo_names:
            text = str(ds.attrs(name)["instruction"])
            if text not in self.instructions:
                self.instructions.append(text)
        self.features = self._features()

    def _features(self) -> dict[str, dict[str, Any]]:
        f: dict[str, dict[str, Any]] = {}
        for view in self.views:
            H, W, C = self.view_shapes[view]
            padded = (H + H % 2, W + W % 2) if self.video.pix_fmt == "yuv420p" else (H, W)
            f[IMAGES + view] = {
                "dtype": "video",
                "shape": [H, W, C],
                "names": ["height", "width", "channels"],
                "info": {
                    "video.height": padded[0],
                    "video.width": padded[1],
                    "video.codec": "h264",
                    "video.pix_fmt": self.video.pix_fmt,
                    "video.is_depth_map": False,
                    "video.fps": self.fps,
                    "video.channels": C,
                    "has_audio": False,
                },
            }
        if self.state_keys:
            names = [f"{k}.{i}" for k, d in zip(self.state_keys, self.state_dims, strict=True) for i in range(d)]
            f[STATE] = {"dtype": "float32", "shape": [len(names)], "names": names}
        if self.action_dim is not None:
            f[ACTION] = {
                "dtype": "float32",
                "shape": [self.action_dim],
                "names": [f"action.{i}" for i in range(self.action_dim)],
            }
        f[HAS_ACTIONS] = {"dtype": "bool", "shape": [1], "names": None}
        if self.states_width:
            f[SIM_STATE] = {"dtype": "float64", "shape": [self.states_width], "names": None}
        for view in self.track_views:
            n = self.track_points[view]
            f[TRACKS + view] = {"dtype": "float32", "shape": [2 * n], "names": None}
            f[TRACKS_VIS + view] = {"dtype": "bool", "shape": [n], "names": None}
        return f | INDEX_FEATURES

    # -- writing ---------------------------------------------------------------------------------
    def run(self) -> ExportReport:
        ds, root = self.ds, self.root
        segments_dir = root / ".segments"
        segments_dir.mkdir(parents=True)
        rows: list[dict[str, Any]] = []  # one per episode, for meta/episodes
        segments: dict[str, list[tuple[Path, int]]] = {v: [] for v in self.views}  # view -> (file, frames)
        moments = {key: _Moments(image=ft["dtype"] == "video") for key, ft in self.features.items() if key != SIM_STATE}
        data_writer: pq.ParquetWriter | None = None
        data_file, data_size, data_files, frames = (0, 0), 0, 0, 0
        schema = self._schema()
        bar = tqdm(ds.demo_names, desc="export-lerobot", unit="ep", disable=not self.progress)
        for i, name in enumerate(bar):
            ep = ds.episode(name)
            where = f"{ds.path} {name}"
            T = ep.length
            for view in self.views:
                shape = ep.obs[f"{view}_rgb"].shape[1:] if f"{view}_rgb" in ep.obs else None
                if shape != self.view_shapes[view]:
                    _fail(
                        where,
                        f"obs/{view}_rgb: frames of {shape}, but {ds.demo_names[0]}'s are "
                        f"{self.view_shapes[view]}; a LeRobot video feature has one shape",
                    )
            columns, extra = self._episode_columns(i, name, ep, frames)
            table = pa.table(columns, schema=schema)
            if data_writer is not None and data_size + table.nbytes >= self.data_bytes:
                data_writer.close()
                data_writer, data_file, data_size = None, _next_file(*data_file, self.chunks_size), 0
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
                    stats[key] = _stats(values) if len(values) else None
            for view in self.views:
                frames_ = ep.obs[f"{view}_rgb"]
                seg = segments_dir / f"{view}-{i:06d}.mp4"
                _encode_segment(frames_, seg, self.fps, self.video)
                segments[view].append((seg, T))
                moments[IMAGES + view].add(frames_)
                stats[IMAGES + view] = _stats(frames_, image=True)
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
        video_files = self._write_videos(segments, rows)
        shutil.rmtree(segments_dir)
        self._write_meta(rows, moments, frames)
        return ExportReport(
            self.root, len(rows), frames, self.fps, self.views, self.track_views, data_files, video_files
        )

    def _schema(self) -> pa.Schema:
        types = {"float32": pa.float32(), "float64": pa.float64(), "int64": pa.int64(), "bool": pa.bool_()}
        fields = []
        for key, ft in self.features.items():
            if ft["dtype"] == "video":
                continue
            t = types[ft["dtype"]]
            fields.append(
                pa.field(key, t if key in INDEX_FEATURES or key == HAS_ACTIONS else pa.list_(t, ft["shape"][0]))
            )
        return pa.schema(fields)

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
        T, ds = ep.length, self.ds
        attrs = ds.attrs(name)
        cols: dict[str, pa.Array] = {}
        if self.state_keys:
            cols[STATE] = _fixed_list(np.concatenate([ep.obs[k] for k in self.state_keys], axis=1).astype(np.float32))
        if self.action_dim is not None:
            actions = ep.actions if ep.actions is not None else np.full((T, self.action_dim), np.nan, np.float32)
            cols[ACTION] = _fixed_list(actions.astype(np.float32))
        cols[HAS_ACTIONS] = pa.array(np.full(T, bool(ep.has_actions)))
        states_dim = 0
        if self.states_width:
            states_dim = ep.states.shape[1]
            padded = np.full((T, self.states_width), np.nan)
            padded[:, :states_dim] = ep.states
            cols[SIM_STATE] = _fixed_list(padded)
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
                    "arrays": {k: _jsonable(v, f"{ds.path} {name} sim/{k}") for k, v in ep.sim.items()},
                    "attrs": {k: _jsonable(v, f"{ds.path} {name} sim attr {k}") for k, v in ep.sim_attrs.items()},
                }
            ),
            "anytraj/attrs": json.dumps(
                {k: _jsonable(v, f"{ds.path} {name} attr {k}") for k, v in attrs.items() if k not in DEMO_ATTRS}
            ),
        }
        for view in self.track_views:
            tracks, vis = self.sidecar.tracks(name, view)  # (T, N, 2), (T, N); checked
            cols[TRACKS + view] = _fixed_list(tracks.reshape(T, -1).astype(np.float32))
            cols[TRACKS_VIS + view] = _fixed_list(vis.astype(bool))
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

    def _write_videos(self, segments: dict[str, list[tuple[Path, int]]], rows: list[dict]) -> int:
        """Group each view's episode segments into files of at most video_files_size_in_mb (an episode
        is never split) and record where each episode lies."""
        count = 0
        for view, segs in segments.items():
            key = IMAGES + view
            groups: list[list[int]] = [[]]
            size = 0
            for i, (seg, _T) in enumerate(segs):
                seg_size = seg.stat().st_size
                if groups[-1] and size + seg_size >= self.video_bytes:
                    groups.append([])
                    size = 0
                groups[-1].append(i)
                size += seg_size
            chunk, file = 0, 0
            for g, members in enumerate(groups):
                if g:
                    chunk, file = _next_file(chunk, file, self.chunks_size)
                path = self.root / VIDEO_PATH.format(video_key=key, chunk_index=chunk, file_index=file)
                _concat([segs[i][0] for i in members], path)
                count += 1
                offset = 0
                for i in members:
                    T = segs[i][1]
                    rows[i] |= {
                        f"videos/{key}/chunk_index": chunk,
                        f"videos/{key}/file_index": file,
                        f"videos/{key}/from_timestamp": offset / self.fps,
                        f"videos/{key}/to_timestamp": (offset + T) / self.fps,
                    }
                    offset += T
        return count

    def _write_meta(self, rows: list[dict], moments: dict[str, _Moments], frames: int) -> None:
        ds, root = self.ds, self.root
        index = {name: i for i, name in enumerate(ds.demo_names)}
        splits = {s: [index[n] for n in ds.mask(s)] for s in ds.splits()}
        lerobot_splits = {s: _ranges(v) for s, v in splits.items()}
        if "train" not in lerobot_splits:
            lerobot_splits["train"] = f"0:{len(rows)}"

        columns: dict[str, list] = {}
        for row in rows:
            row = dict(row)
            stats = row.pop("_stats")
            row["meta/episodes/chunk_index"], row["meta/episodes/file_index"] = 0, 0
            for key in self.features:
                if key in moments:
                    for stat in ("min", "max", "mean", "std", "count"):
                        s = stats.get(key)
                        row[f"stats/{key}/{stat}"] = None if s is None else s[stat]
            for k, v in row.items():
                columns.setdefault(k, []).append(v)
        path = root / EPISODES_PATH.format(chunk_index=0, file_index=0)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.table(columns), path, compression="snappy")
        pq.write_table(_task_table(self.instructions), root / TASKS_PATH)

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
        _write_json(root / INFO_PATH, info)
        _write_json(root / STATS_PATH, {k: m.result() for k, m in moments.items() if m.result() is not None})


# --------------------------------------------------------------------------------------------
# Import: read and check a LeRobot folder
# --------------------------------------------------------------------------------------------


def _sanitize(name: str, prefix: str) -> str:
    """A feature key -> a native name: "observation.images.cam_high" -> "cam_high"."""
    name = name.removeprefix(prefix) if name.startswith(prefix) else name.removeprefix("observation.")
    name = re.sub(r"[^A-Za-z0-9_]", "_", name) or "camera"
    return name if name[0].isalpha() else f"cam_{name}"


def _valid_layout(layout: Any, width: int) -> bool:
    if not isinstance(layout, list) or not all(isinstance(x, list) and len(x) == 2 for x in layout):
        return False
    return (
        all(isinstance(k, str) and isinstance(d, int) and d > 0 for k, d in layout)
        and sum(d for _, d in layout) == width
    )


def _column_values(column: pa.ChunkedArray | pa.Array, width: int, where: str) -> np.ndarray:
    """A parquet column -> (n, width) numpy: fixed-size or variable lists of `width` values, or scalars
    when width is 1."""
    arr = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    if arr.null_count:
        _fail(where, f"{arr.null_count} null rows; expected a value in every frame")
    if pa.types.is_fixed_size_list(arr.type) or pa.types.is_list(arr.type) or pa.types.is_large_list(arr.type):
        if pa.types.is_fixed_size_list(arr.type):
            if arr.type.list_size != width:
                _fail(where, f"expected lists of {width} values (the declared shape), found {arr.type.list_size}")
        else:
            lengths = pc.list_value_length(arr).to_numpy(zero_copy_only=False)
            bad = np.flatnonzero(lengths != width)
            if len(bad):
                _fail(
                    where,
                    f"expected lists of {width} values (the declared shape), found {lengths[bad[0]]} in row {bad[0]}",
                )
        values = arr.flatten()
        if pa.types.is_list(values.type) or pa.types.is_fixed_size_list(values.type):
            _fail(where, f"expected a list of numbers per frame, found {arr.type}")
        return values.to_numpy(zero_copy_only=False).reshape(len(arr), width)
    if width != 1:
        _fail(where, f"expected lists of {width} values (the declared shape), found scalars of {arr.type}")
    return arr.to_numpy(zero_copy_only=False).reshape(-1, 1)


@dataclass
class _Source:
    """Where an episode's data and frames lie."""

    index: int
    length: int
    data_file: Path
    videos: dict[str, tuple[Path, int]]  # feature key -> (file, first frame)
    meta: dict[str, Any]  # its meta/episodes row (needed columns only)


class _LeRobotFolder:
    """A LeRobot v3.0 folder, checked on open (module docstring) without decoding any video."""

    def __init__(self, root: Path) -> None:
        self.root = root
        if not root.exists():
            raise FileNotFoundError(f"{root}: no such LeRobot dataset folder")
        if not root.is_dir():
            _fail(root, "is a file; a LeRobot dataset is a folder holding meta/info.json")
        self._read_info()
        self._read_tasks()
        self._read_episodes()
        self._check_data()
        self._check_videos()

    # -- meta/info.json ---------------------------------------------------------------------------
    def _read_info(self) -> None:
        path = self.root / INFO_PATH
        self.info_path = path
        if not path.is_file():
            _fail(path, "missing: a LeRobot v3.0 dataset folder holds meta/info.json")
        try:
            info = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            _fail(path, f"not valid JSON ({e})")
        if not isinstance(info, dict):
            _fail(path, f"expected a JSON object, found a JSON {type(info).__name__}")
        version = info.get("codebase_version")
        if version != CODEBASE_VERSION:
            hint = (
                " (convert it with LeRobot's convert_dataset_v21_to_v30 first)" if str(version).startswith("v2") else ""
            )
            _fail(path, f"codebase_version: expected {CODEBASE_VERSION!r}, found {version!r}{hint}")
        fps = info.get("fps")
        if not isinstance(fps, int | float) or isinstance(fps, bool) or not fps > 0:
            _fail(path, f"fps: expected a number > 0, found {fps!r}")
        self.fps = float(fps)
        features = info.get("features")
        if not isinstance(features, dict) or not features:
            _fail(path, f"features: expected an object of features, found {features!r}")
        for key, ft in features.items():
            if not isinstance(ft, dict) or not isinstance(ft.get("dtype"), str):
                _fail(path, f"features.{key}: expected an object with a 'dtype' string, found {ft!r}")
            shape = ft.get("shape")
            if not isinstance(shape, list) or not shape or not all(isinstance(d, int) and d > 0 for d in shape):
                _fail(path, f"features.{key}.shape: expected a list of positive integers, found {shape!r}")
        for key in ("episode_index", "frame_index", "task_index"):
            if key not in features:
                _fail(path, f"features: missing {key!r} (every LeRobot dataset has {sorted(INDEX_FEATURES)})")
        if not isinstance(info.get("data_path"), str):
            _fail(path, f"data_path: expected a path template such as {DATA_PATH!r}, found {info.get('data_path')!r}")
        self.info, self.features = info, features
        block = info.get("anytraj")
        self.block: dict[str, Any] = block if isinstance(block, dict) and block.get("layout") == LAYOUT_VERSION else {}

        self.cameras = [k for k, ft in features.items() if ft["dtype"] in ("video", "image")]
        if not self.cameras:
            _fail(path, "features: no video or image feature; an anytraj episode needs at least one camera")
        if any(features[k]["dtype"] == "video" for k in self.cameras) and not isinstance(info.get("video_path"), str):
            _fail(
                path, f"video_path: expected a path template such as {VIDEO_PATH!r}, found {info.get('video_path')!r}"
            )
        self.camera_hw: dict[str, tuple[int, int]] = {}
        for key in self.cameras:
            shape, names = features[key]["shape"], features[key].get("names")
            names = names if isinstance(names, list) else []
            if len(shape) != 3:
                _fail(path, f"features.{key}.shape: expected (height, width, 3), found {shape}")
            if len(names) == 3 and str(names[0]).startswith("channel"):
                c, h, w = shape
            else:
                h, w, c = shape
            if c != 3:
                _fail(path, f"features.{key}.shape: expected 3 colour channels, found {shape} (names {names})")
            self.camera_hw[key] = (h, w)
        views = self.block.get("views") if isinstance(self.block.get("views"), dict) else {}
        self.view_of = {k: str(views.get(k) or _sanitize(k, IMAGES)) for k in self.cameras}
        if len(set(self.view_of.values())) != len(self.cameras):
            _fail(path, f"features: cameras {self.cameras} map to repeated view names {list(self.view_of.values())}")

        # The numeric per-frame features and what they become.
        self.tracks: dict[str, tuple[str, str, int]] = {}  # view -> (tracks key, vis key, N)
        for key in features:
            if key.startswith(TRACKS):
                cam = IMAGES + key.removeprefix(TRACKS)
                vis_key = TRACKS_VIS + key.removeprefix(TRACKS)
                if cam not in self.view_of:
                    _fail(path, f"features.{key}: tracks of camera {cam!r}, which is not a feature")
                if vis_key not in features:
                    _fail(path, f"features.{key}: tracks without their visibility feature {vis_key!r}")
                n2, (n,) = features[key]["shape"][0], features[vis_key]["shape"][:1]
                if len(features[key]["shape"]) != 1 or n2 != 2 * n:
                    _fail(
                        path,
                        f"features.{key}.shape: expected [{2 * n}] (2 x the {n} points of {vis_key}), "
                        f"found {features[key]['shape']}",
                    )
                self.tracks[self.view_of[cam]] = (key, vis_key, n)
        taken = set(self.view_of.values())
        self.obs_of: dict[str, str] = {}  # numeric observation feature -> obs key
        self.skipped: list[str] = []
        for key, ft in features.items():
            numeric = ft["dtype"] in ("float32", "float64", "float16", "int64", "int32", "bool")
            if key in self.cameras or key in INDEX_FEATURES or key in (ACTION, HAS_ACTIONS):
                continue
            if key == SIM_STATE and self.block:  # its width per episode is in anytraj/states_dim
                continue
            if key.startswith((TRACKS, TRACKS_VIS)):
                continue
            if key.startswith("observation.") and numeric and len(ft["shape"]) == 1 and ft["dtype"] != "bool":
                name = _sanitize(key, "observation.")
                name = name + "_" if name.endswith("_rgb") or f"{name}_rgb" in taken else name
                self.obs_of[key] = name
            else:
                self.skipped.append(key)
        layout = self.block.get("state_layout")
        width = features[STATE]["shape"][0] if STATE in features else None
        if layout is not None and width is not None and not _valid_layout(layout, width):
            _fail(
                path,
                f"anytraj.state_layout: expected [[key, width], ...] summing to {STATE}'s {width}, found {layout!r}",
            )
        if ACTION in features and len(features[ACTION]["shape"]) != 1:
            _fail(path, f"features.{ACTION}.shape: expected [A], found {features[ACTION]['shape']}")

    # -- meta/tasks.parquet ----------------------------------------------------------------------
    def _read_tasks(self) -> None:
        path = self.root / TASKS_PATH
        if not path.is_file():
            _fail(path, "missing: a LeRobot v3.0 dataset folder holds meta/tasks.parquet (task_index -> task)")
        try:
            table = pq.read_table(path)
        except (pa.ArrowInvalid, OSError) as e:
            _fail(path, f"not a readable parquet file ({e})")
        names = table.column_names
        text_col = "task" if "task" in names else "__index_level_0__" if "__index_level_0__" in names else None
        if text_col is None and table.schema.metadata and b"pandas" in table.schema.metadata:
            index_cols = json.loads(table.schema.metadata[b"pandas"]).get("index_columns", [])
            text_col = next((c for c in index_cols if isinstance(c, str) and c in names), None)
        if "task_index" not in names or text_col is None:
            _fail(path, f"expected columns 'task_index' and the task text (the index, or 'task'), found {names}")
        self.tasks = dict(zip(table["task_index"].to_pylist(), map(str, table[text_col].to_pylist()), strict=True))

    # -- meta/episodes ---------------------------------------------------------------------------
    def _read_episodes(self) -> None:
        folder = self.root / EPISODES_DIR
        files = sorted(folder.glob("*/*.parquet"))
        if not files:
            _fail(folder, "missing: no chunk-XXX/file-YYY.parquet of episode metadata")
        video_keys = [k for k in self.cameras if self.features[k]["dtype"] == "video"]
        required = ["episode_index", "length", "data/chunk_index", "data/file_index"]
        for key in video_keys:
            required += [f"videos/{key}/{c}" for c in ("chunk_index", "file_index", "from_timestamp", "to_timestamp")]
        rows: list[dict[str, Any]] = []
        for file in files:
            try:
                schema = pq.read_schema(file)
            except (pa.ArrowInvalid, OSError) as e:
                _fail(file, f"not a readable parquet file ({e})")
            missing = [c for c in required if c not in schema.names]
            if missing:
                _fail(file, f"missing column(s) {missing} (expected for every episode)")
            wanted = [c for c in schema.names if not c.startswith("stats/")]
            rows += pq.read_table(file, columns=wanted).to_pylist()
        rows.sort(key=lambda r: r["episode_index"])
        indices = [r["episode_index"] for r in rows]
        if indices != list(range(len(rows))):
            _fail(folder, f"episode_index: expected 0..{len(rows) - 1} once each, found {indices[:10]}...")
        total = self.info.get("total_episodes")
        if total is not None and total != len(rows):
            _fail(self.info_path, f"total_episodes is {total}, but {folder} describes {len(rows)} episodes")
        self.sources: list[_Source] = []
        for r in rows:
            where = f"{folder} episode {r['episode_index']}"
            if not isinstance(r["length"], int) or r["length"] < 1:
                _fail(where, f"length: expected at least 1 frame, found {r['length']!r}")
            if (
                "dataset_from_index" in r
                and "dataset_to_index" in r
                and r["dataset_to_index"] - r["dataset_from_index"] != r["length"]
            ):
                _fail(
                    where,
                    f"dataset_to_index - dataset_from_index = {r['dataset_to_index'] - r['dataset_from_index']}, "
                    f"but length is {r['length']}",
                )
            data = self.root / self.info["data_path"].format(
                chunk_index=r["data/chunk_index"], file_index=r["data/file_index"]
            )
            videos = {}
            for key in video_keys:
                file = self.root / self.info["video_path"].format(
                    video_key=key, chunk_index=r[f"videos/{key}/chunk_index"], file_index=r[f"videos/{key}/file_index"]
                )
                start = round(r[f"videos/{key}/from_timestamp"] * self.fps)
                videos[key] = (file, start)
            self.sources.append(_Source(r["episode_index"], r["length"], data, videos, r))

    # -- data/*.parquet: read once to check, again when importing ----------------------------------
    def _check_data(self) -> None:
        self.widths: dict[str, int] = {}
        for key, ft in self.features.items():
            if ft["dtype"] not in ("video", "image", "string"):
                self.widths[key] = ft["shape"][0]
        own = (ACTION, HAS_ACTIONS, SIM_STATE) if self.block else (ACTION, HAS_ACTIONS)
        wanted = (*INDEX_FEATURES, *own, *self.obs_of)
        self.columns = [k for k in self.widths if k in wanted or k.startswith((TRACKS, TRACKS_VIS))]
        self.columns += [k for k in self.cameras if self.features[k]["dtype"] == "image"]
        by_file: dict[Path, list[_Source]] = {}
        for src in self.sources:
            by_file.setdefault(src.data_file, []).append(src)
        for file, sources in by_file.items():
            if not file.is_file():
                _fail(
                    file,
                    f"missing: data of episode(s) {[s.index for s in sources][:10]} (meta/episodes data/chunk_index, data/file_index)",
                )
            for src in sources:
                self._episode_rows(src)  # checks columns, sizes and rows

    def _table(self, file: Path) -> tuple[pa.Table, dict[int, np.ndarray]]:
        """A data file's needed columns (the last one read is kept) and each episode's row indices."""
        if getattr(self, "_cached", (None,))[0] != file:
            try:
                schema = pq.read_schema(file)
            except (pa.ArrowInvalid, OSError) as e:
                _fail(file, f"not a readable parquet file ({e})")
            missing = [c for c in self.columns if c not in schema.names]
            if missing:
                _fail(file, f"missing column(s) {missing}, declared as features in {INFO_PATH}")
            table = pq.read_table(file, columns=self.columns)
            episode = _column_values(table["episode_index"], 1, f"{file} column 'episode_index'")[:, 0]
            order = np.argsort(episode, kind="stable")
            values, starts = np.unique(episode[order], return_index=True)
            rows = dict(zip(values.tolist(), np.split(order, starts[1:]), strict=True)) if len(order) else {}
            self._cached = (file, table, rows)
        return self._cached[1], self._cached[2]

    def _episode_rows(self, src: _Source) -> dict[str, Any]:
        """The episode's frames of every numeric column as (T, D) numpy, checked; image columns as arrow."""
        table, by_episode = self._table(src.data_file)
        where = f"{src.data_file} episode {src.index}"
        indices = by_episode.get(src.index, np.zeros(0, dtype=np.int64))
        if len(indices) != src.length:
            _fail(where, f"{len(indices)} rows, but meta/episodes gives length {src.length}")
        rows = table.take(pa.array(indices))
        frame_index = _column_values(rows["frame_index"], 1, f"{where} column 'frame_index'")[:, 0]
        order = np.argsort(frame_index, kind="stable")
        if not np.array_equal(frame_index[order], np.arange(src.length)):
            _fail(
                where,
                f"frame_index: expected 0..{src.length - 1} once each, found {np.sort(frame_index)[:8].tolist()}...",
            )
        rows = rows.take(pa.array(order))
        out: dict[str, Any] = {}
        for key in self.columns:
            if key in self.widths:
                out[key] = _column_values(rows[key], self.widths[key], f"{where} column {key!r}")
            else:
                out[key] = rows[key]
        return out

    # -- videos: present, frame size, long enough ------------------------------------------------
    def _check_videos(self) -> None:
        import imageio.v2 as imageio

        needed: dict[tuple[str, Path], list[_Source]] = {}
        for src in self.sources:
            for key, (file, _start) in src.videos.items():
                needed.setdefault((key, file), []).append(src)
        for (key, file), sources in needed.items():
            if not file.is_file():
                eps = [s.index for s in sources][:10]
                _fail(file, f"missing: video of feature {key!r} for episode(s) {eps} (meta/episodes videos/{key}/...)")
            try:
                reader = imageio.get_reader(file, format="FFMPEG")
                meta = reader.get_meta_data()
                reader.close()
            except Exception as e:  # imageio raises many kinds for unreadable files
                _fail(file, f"cannot read as a video ({e})")
            W, H = meta.get("size", (0, 0))
            h, w = self.camera_hw[key]
            if not (h <= H <= h + 1 and w <= W <= w + 1):
                _fail(file, f"frames are {H}x{W}, but {INFO_PATH} features.{key}.shape says {h}x{w}")
            duration = float(meta.get("duration") or 0.0)
            last = max(s.videos[key][1] + s.length for s in sources)
            if duration * self.fps < last - 1.5:  # ffmpeg reports the duration to 1/100 s
                _fail(
                    file,
                    f"{duration:.2f} s long ({duration * self.fps:.0f} frames at {self.fps:g} fps), but "
                    f"episode(s) up to {sources[-1].index} need {last} frames (to_timestamp)",
                )


class _Frames:
    """Reads frames of the video files in order, reopening a file only to go back."""

    def __init__(self) -> None:
        self._open: dict[str, tuple[Path, Iterator[np.ndarray], Any, int]] = {}  # key -> (file, frames, reader, next)

    def read(self, key: str, file: Path, start: int, T: int, hw: tuple[int, int]) -> np.ndarray:
        import imageio.v2 as imageio

        current = self._open.get(key)
        if current is None or current[0] != file or current[3] > start:
            if current is not None:
                current[2].close()
            reader = imageio.get_reader(file, format="FFMPEG")
            current = (file, iter(reader), reader, 0)
        file_, frames, reader, pos = current
        h, w = hw
        out = np.empty((T, h, w, 3), dtype=np.uint8)
        try:
            for _ in range(start - pos):
                next(frames)
            for t in range(T):
                out[t] = next(frames)[:h, :w, :3]
        except StopIteration:
            reader.close()
            self._open.pop(key, None)
            _fail(
                file,
                f"ends before frame {start + T - 1} (from_timestamp {start}..{start + T} frames) of feature {key!r}",
            )
        except Exception as e:
            reader.close()
            self._open.pop(key, None)
            _fail(file, f"cannot decode feature {key!r} ({e})")
        self._open[key] = (file_, frames, reader, start + T)
        return out

    def close(self) -> None:
        for _, _, reader, _ in self._open.values():
            reader.close()
        self._open.clear()


def _decode_image(value: Any, where: str) -> np.ndarray:
    import cv2

    data = value.get("bytes") if isinstance(value, dict) else value
    if not isinstance(data, bytes):
        _fail(where, "expected an image struct with PNG/JPEG 'bytes'")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        _fail(where, "cannot decode the image bytes")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def import_lerobot(
    folder: str | Path,
    out: str | Path,
    tracks_out: str | Path | None = None,
    overwrite: bool = False,
    progress: bool = True,
) -> ImportReport:
    """Read the LeRobot v3.0 folder `folder` into the native dataset `out`, and its track features
    into the sidecar `tracks_out` (default: `out`'s `.tracks.h5`). See the module docstring."""
    folder, out = Path(folder), Path(out)
    tracks_out = sidecar_path(out) if tracks_out is None else Path(tracks_out)
    if out.is_dir():
        raise FileExistsError(f"--out {out} is a folder; give the dataset's file name, e.g. data/lerobot.h5")
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out} exists; pass --overwrite to replace it")
    src = _LeRobotFolder(folder)  # every check that needs no decoding, before anything is written
    if src.tracks and tracks_out.exists() and not overwrite:
        raise FileExistsError(f"{tracks_out} exists; pass --overwrite to replace it")
    if src.tracks and tracks_out.resolve() == out.resolve():
        raise ValueError(f"--tracks-out {tracks_out} is the dataset itself; the sidecar must be another file")

    pid = os.getpid()
    tmp, tmp_tracks = out.with_name(f"{out.name}.import-{pid}"), tracks_out.with_name(f"{tracks_out.name}.import-{pid}")
    try:
        report = _import(src, folder, out, tmp, tmp_tracks if src.tracks else None, progress)
        os.replace(tmp, out)
        if src.tracks:
            os.replace(tmp_tracks, tracks_out)
            report.tracks = tracks_out
    finally:
        for path in (tmp, tmp_tracks):
            path.unlink(missing_ok=True)
    return report


def _env_args(src: _LeRobotFolder, folder: Path) -> dict:
    if isinstance(src.block.get("env_args"), dict):
        return src.block["env_args"]
    return {
        "env_name": "lerobot",
        "type": "lerobot",
        "source": folder.name,
        "robot_type": src.info.get("robot_type"),
        "fps": src.fps,
    }


def _import(
    src: _LeRobotFolder, folder: Path, out: Path, tmp: Path, tmp_tracks: Path | None, progress: bool
) -> ImportReport:
    block = src.block
    names = [str(s.meta.get("anytraj/demo") or f"demo_{s.index}") for s in src.sources]
    if len(set(names)) != len(names) or not all(re.fullmatch(r"demo_\d+", n) for n in names):
        names = [f"demo_{s.index}" for s in src.sources]
    layout = block.get("state_layout") if STATE in src.features else None
    frames_reader = _Frames()
    extras: dict[str, dict] = {}
    labeled = 0
    tracks_file = h5py.File(tmp_tracks, "w") if tmp_tracks is not None else None
    try:
        with DatasetWriter(tmp, env_args=_env_args(src, folder)) as writer:
            bar = tqdm(
                list(zip(src.sources, names, strict=True)), desc="import-lerobot", unit="ep", disable=not progress
            )
            for s, name in bar:
                where = f"{s.data_file} episode {s.index}"
                cols = src._episode_rows(s)
                T, meta = s.length, s.meta
                obs: dict[str, np.ndarray] = {}
                for key in src.cameras:
                    view = src.view_of[key]
                    if key in s.videos:
                        file, start = s.videos[key]
                        obs[f"{view}_rgb"] = frames_reader.read(key, file, start, T, src.camera_hw[key])
                    else:
                        images = [_decode_image(v, f"{where} column {key!r}") for v in cols[key].to_pylist()]
                        obs[f"{view}_rgb"] = np.stack(images).astype(np.uint8)
                        if obs[f"{view}_rgb"].shape[1:3] != src.camera_hw[key]:
                            _fail(
                                where,
                                f"{key}: images of {obs[f'{view}_rgb'].shape[1:3]}, declared {src.camera_hw[key]}",
                            )
                for key, obs_key in src.obs_of.items():
                    values = cols[key].astype(np.float32)
                    if key == STATE and layout:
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
                        _fail(
                            where,
                            f"column 'action': NaN in {int((~finite).sum())} of {T} frames; expected actions "
                            "in every frame or none (an action-free episode)",
                        )
                if HAS_ACTIONS in cols:
                    flags = cols[HAS_ACTIONS][:, 0].astype(bool)
                    if flags.min() != flags.max():
                        _fail(where, "column 'has_actions': changes within the episode; expected one value")
                    has_actions = bool(flags[0])
                else:
                    has_actions = bool(meta.get("anytraj/has_actions", actions is not None))
                if has_actions and actions is None:
                    _fail(where, "has_actions is true, but the episode holds no actions (missing or NaN)")
                labeled += has_actions
                states = None
                if SIM_STATE in cols and int(meta.get("anytraj/states_dim") or 0) > 0:
                    states = np.ascontiguousarray(
                        cols[SIM_STATE][:, : int(meta["anytraj/states_dim"])], dtype=np.float64
                    )
                sim, sim_attrs = {}, {}
                if meta.get("anytraj/sim"):
                    packed = json.loads(meta["anytraj/sim"])
                    sim = {k: _from_jsonable(v) for k, v in packed.get("arrays", {}).items()}
                    sim_attrs = {k: _from_jsonable(v) for k, v in packed.get("attrs", {}).items()}
                task_index = int(cols["task_index"][0, 0])
                if task_index not in src.tasks:
                    _fail(where, f"task_index {task_index} is not in {TASKS_PATH} ({sorted(src.tasks)[:10]})")
                instruction = src.tasks[task_index]
                seed = meta.get("anytraj/seed")
                episode = Episode(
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
                writer.add(episode, name=name)
                if meta.get("anytraj/attrs"):
                    extras[name] = json.loads(meta["anytraj/attrs"])
                if tracks_file is not None:
                    _write_tracks(tracks_file, src, cols, meta, name, T)
            for split, members in _splits(src, names).items():
                writer.set_mask(split, members)
        frames_reader.close()
        if extras:
            with h5py.File(tmp, "r+") as f:
                for name, attrs in extras.items():
                    for k, v in attrs.items():
                        if k not in DEMO_ATTRS:
                            f[f"data/{name}"].attrs[k] = _from_jsonable(v)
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


def _write_tracks(f: h5py.File, src: _LeRobotFolder, cols: dict, meta: dict, name: str, T: int) -> None:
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


def _finish_tracks(f: h5py.File, src: _LeRobotFolder, out: Path, fingerprint: str) -> None:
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


def _splits(src: _LeRobotFolder, names: list[str]) -> dict[str, list[str]]:
    """The native splits: exact from the anytraj block, else from info.json "splits" ranges."""
    n = len(names)
    exact = src.block.get("splits")
    if isinstance(exact, dict):
        out = {}
        for split, indices in exact.items():
            if not isinstance(indices, list) or not all(isinstance(i, int) and 0 <= i < n for i in indices):
                _fail(src.info_path, f"anytraj.splits.{split}: expected episode indices in [0, {n}), found {indices!r}")
            out[split] = [names[i] for i in indices]
        return out
    splits = src.info.get("splits") or {}
    if not isinstance(splits, dict):
        _fail(src.info_path, f"splits: expected an object of 'start:end' ranges, found {splits!r}")
    out = {str(k): [names[i] for i in _parse_ranges(v, f"{src.info_path} splits.{k}", n)] for k, v in splits.items()}
    out.setdefault("train", list(names))
    return out


def default_fps(dataset: str | Path) -> int:
    """The fps `export_lerobot` uses for `dataset` when none is given."""
    with Dataset(dataset, validate=False) as ds:
        return _default_fps(ds.env_args)
