"""What a LeRobot v3.0 folder holds, as this package writes and reads it: the paths, the feature
keys, the info.json features of an export, and the encodings of what LeRobot has no field for
(splits as episode ranges, attrs and arrays as JSON)."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any, NoReturn

import numpy as np
import pyarrow as pa

from anytraj.data.format import DatasetFormatError

CODEBASE_VERSION = "v3.0"
LAYOUT_VERSION = 1  # info["anytraj"]["layout"]: this package's use of the format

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


def fail(where: str | Path, msg: str) -> NoReturn:
    raise DatasetFormatError(f"{where}: {msg}")


def next_file(chunk: int, file: int, chunks_size: int) -> tuple[int, int]:
    """The (chunk, file) after this one: a new chunk every chunks_size files."""
    return (chunk + 1, 0) if file == chunks_size - 1 else (chunk, file + 1)


# -- the features of an export ------------------------------------------------------------------


def export_features(
    view_shapes: dict[str, tuple[int, int, int]],
    fps: int,
    pix_fmt: str,
    state_layout: list[tuple[str, int]],
    action_dim: int | None,
    states_width: int,
    track_points: dict[str, int],
) -> dict[str, dict[str, Any]]:
    """info.json "features" (package docstring): per view its (H, W, 3) frames, the proprio keys and
    their widths, the action width (None: no episode has actions), the widest sim state (0: not every
    episode has one) and per tracked view its number of points."""
    f: dict[str, dict[str, Any]] = {}
    for view, (H, W, C) in view_shapes.items():
        padded = (H + H % 2, W + W % 2) if pix_fmt == "yuv420p" else (H, W)  # yuv420p needs even sizes
        f[IMAGES + view] = {
            "dtype": "video",
            "shape": [H, W, C],
            "names": ["height", "width", "channels"],
            "info": {
                "video.height": padded[0],
                "video.width": padded[1],
                "video.codec": "h264",
                "video.pix_fmt": pix_fmt,
                "video.is_depth_map": False,
                "video.fps": fps,
                "video.channels": C,
                "has_audio": False,
            },
        }
    if state_layout:
        names = [f"{k}.{i}" for k, d in state_layout for i in range(d)]
        f[STATE] = {"dtype": "float32", "shape": [len(names)], "names": names}
    if action_dim is not None:
        f[ACTION] = {"dtype": "float32", "shape": [action_dim], "names": [f"action.{i}" for i in range(action_dim)]}
    f[HAS_ACTIONS] = {"dtype": "bool", "shape": [1], "names": None}
    if states_width:
        f[SIM_STATE] = {"dtype": "float64", "shape": [states_width], "names": None}
    for view, n in track_points.items():
        f[TRACKS + view] = {"dtype": "float32", "shape": [2 * n], "names": None}
        f[TRACKS_VIS + view] = {"dtype": "bool", "shape": [n], "names": None}
    return f | INDEX_FEATURES


def arrow_schema(features: dict[str, dict[str, Any]]) -> pa.Schema:
    """The data parquet files' schema: scalars for the index features and has_actions, fixed-size
    lists for the others; videos are not columns."""
    types = {"float32": pa.float32(), "float64": pa.float64(), "int64": pa.int64(), "bool": pa.bool_()}
    fields = []
    for key, ft in features.items():
        if ft["dtype"] == "video":
            continue
        t = types[ft["dtype"]]
        fields.append(pa.field(key, t if key in INDEX_FEATURES or key == HAS_ACTIONS else pa.list_(t, ft["shape"][0])))
    return pa.schema(fields)


# -- splits as LeRobot's episode ranges --------------------------------------------------------


def ranges(indices: list[int]) -> str:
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


def parse_ranges(text: Any, where: str, n: int) -> list[int]:
    """ "0:3,5:7" -> [0, 1, 2, 5, 6], each range within [0, n]."""
    if not isinstance(text, str):
        fail(where, f"expected a string of 'start:end' episode ranges, found {text!r}")
    indices: list[int] = []
    for part in filter(None, (p.strip() for p in text.split(","))):
        m = re.fullmatch(r"(\d+):(\d+)", part)
        if not m or not int(m.group(1)) <= int(m.group(2)) <= n:
            fail(where, f"expected 'start:end' episode ranges within 0:{n}, found {text!r}")
        indices += range(int(m.group(1)), int(m.group(2)))
    return indices


# -- attrs and sim arrays as JSON (the anytraj/sim and anytraj/attrs columns) ------------------


def jsonable(value: Any, where: str) -> Any:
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
        return [jsonable(v, where) for v in value]
    raise ValueError(f"{where}: a {type(value).__name__} cannot be exported as JSON")


def from_jsonable(value: Any) -> Any:
    """The inverse of `jsonable` (lists come back as arrays, as h5py reads them)."""
    if isinstance(value, dict) and "__ndarray__" in value:
        return np.array(value["data"], dtype=np.dtype(value["__ndarray__"])).reshape(value["shape"])
    if isinstance(value, list):
        return np.array(value)
    return value
