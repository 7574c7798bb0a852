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
    sim_state                      float64 (S,)     simulator states, when every episode has them; zero-padded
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

Every feature but the indices has its stats in stats.json (LeRobot's validator `lerobot-doctor`
warns of one that has none); a dimension that never changes keeps std 0, which LeRobot's
normaliser takes (it adds eps), and is listed in info["anytraj"]["constant_dims"] (see stats.py).

What only anytraj reads is kept under "anytraj" in info.json (env_args, state_layout, views, the
tracker and its parameters, the exact splits, constant_dims) and in `anytraj/...` columns of meta/episodes (demo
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

The package, bottom up: layout.py (paths, feature keys, the features of an export, splits and attrs
encoded for LeRobot), tables.py (arrow columns and parquet), stats.py (meta/stats.json and the
per-episode stats), video.py (episodes' mp4 segments, joined, read back), export.py (HDF5 -> LeRobot),
folder.py (a LeRobot folder read and checked, with its errors), importer.py (LeRobot -> HDF5).
"""

from anytraj.interop.lerobot.export import ExportReport, default_fps, export_lerobot
from anytraj.interop.lerobot.importer import ImportReport, import_lerobot
from anytraj.interop.lerobot.layout import (
    CODEBASE_VERSION,
    DEFAULT_CHUNK_SIZE,
    DEFAULT_DATA_FILE_SIZE_IN_MB,
    DEFAULT_FPS,
    DEFAULT_VIDEO_FILE_SIZE_IN_MB,
    LAYOUT_VERSION,
)
from anytraj.interop.lerobot.video import VideoConfig

__all__ = [
    "CODEBASE_VERSION",
    "DEFAULT_CHUNK_SIZE",
    "DEFAULT_DATA_FILE_SIZE_IN_MB",
    "DEFAULT_FPS",
    "DEFAULT_VIDEO_FILE_SIZE_IN_MB",
    "LAYOUT_VERSION",
    "ExportReport",
    "ImportReport",
    "VideoConfig",
    "default_fps",
    "export_lerobot",
    "import_lerobot",
]
