"""A LeRobot v3.0 folder, read and checked before anything is imported, without decoding a video:
info.json (present, codebase_version, fps, features and what each becomes), meta/tasks.parquet,
the episodes metadata, every data parquet file (columns, list sizes against the declared shapes,
rows per episode) and every video file (present, frame size, duration). Each error names the file
and what was expected."""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from anytraj.interop.lerobot.layout import (
    ACTION,
    CODEBASE_VERSION,
    DATA_PATH,
    EPISODES_DIR,
    HAS_ACTIONS,
    IMAGES,
    INDEX_FEATURES,
    INFO_PATH,
    LAYOUT_VERSION,
    SIM_STATE,
    STATE,
    TASKS_PATH,
    TRACKS,
    TRACKS_VIS,
    VIDEO_PATH,
    fail,
)
from anytraj.interop.lerobot.tables import column_values, read_schema
from anytraj.interop.lerobot.video import video_meta


@dataclass
class Source:
    """Where an episode's data and frames lie."""

    index: int
    length: int
    data_file: Path
    videos: dict[str, tuple[Path, int]]  # feature key -> (file, first frame)
    meta: dict[str, Any]  # its meta/episodes row (needed columns only)


class LeRobotFolder:
    """A LeRobot v3.0 folder, checked on open (module docstring)."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self._cached: tuple[Path | None, pa.Table | None, dict[int, np.ndarray]] = (None, None, {})
        if not root.exists():
            raise FileNotFoundError(f"{root}: no such LeRobot dataset folder")
        if not root.is_dir():
            fail(root, "is a file; a LeRobot dataset is a folder holding meta/info.json")
        self._read_info()
        self._read_cameras()
        self._read_numeric_features()
        self._read_tasks()
        self._read_episodes()
        self._check_data()
        self._check_videos()

    # -- meta/info.json ---------------------------------------------------------------------------
    def _read_info(self) -> None:
        path = self.root / INFO_PATH
        self.info_path = path
        if not path.is_file():
            fail(path, "missing: a LeRobot v3.0 dataset folder holds meta/info.json")
        try:
            info = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            fail(path, f"not valid JSON ({e})")
        if not isinstance(info, dict):
            fail(path, f"expected a JSON object, found a JSON {type(info).__name__}")
        version = info.get("codebase_version")
        if version != CODEBASE_VERSION:
            hint = (
                " (convert it with LeRobot's convert_dataset_v21_to_v30 first)" if str(version).startswith("v2") else ""
            )
            fail(path, f"codebase_version: expected {CODEBASE_VERSION!r}, found {version!r}{hint}")
        fps = info.get("fps")
        if not isinstance(fps, int | float) or isinstance(fps, bool) or not fps > 0:
            fail(path, f"fps: expected a number > 0, found {fps!r}")
        self.fps = float(fps)
        features = info.get("features")
        if not isinstance(features, dict) or not features:
            fail(path, f"features: expected an object of features, found {features!r}")
        for key, ft in features.items():
            if not isinstance(ft, dict) or not isinstance(ft.get("dtype"), str):
                fail(path, f"features.{key}: expected an object with a 'dtype' string, found {ft!r}")
            shape = ft.get("shape")
            if not isinstance(shape, list) or not shape or not all(isinstance(d, int) and d > 0 for d in shape):
                fail(path, f"features.{key}.shape: expected a list of positive integers, found {shape!r}")
        for key in ("episode_index", "frame_index", "task_index"):
            if key not in features:
                fail(path, f"features: missing {key!r} (every LeRobot dataset has {sorted(INDEX_FEATURES)})")
        if not isinstance(info.get("data_path"), str):
            fail(path, f"data_path: expected a path template such as {DATA_PATH!r}, found {info.get('data_path')!r}")
        self.info, self.features = info, features
        block = info.get("anytraj")
        self.block: dict[str, Any] = block if isinstance(block, dict) and block.get("layout") == LAYOUT_VERSION else {}

    def _read_cameras(self) -> None:
        """The video or image features: their frame size and the native view each becomes."""
        path, info, features = self.info_path, self.info, self.features
        self.cameras = [k for k, ft in features.items() if ft["dtype"] in ("video", "image")]
        if not self.cameras:
            fail(path, "features: no video or image feature; an anytraj episode needs at least one camera")
        if any(features[k]["dtype"] == "video" for k in self.cameras) and not isinstance(info.get("video_path"), str):
            fail(path, f"video_path: expected a path template such as {VIDEO_PATH!r}, found {info.get('video_path')!r}")
        self.camera_hw: dict[str, tuple[int, int]] = {}
        for key in self.cameras:
            shape, names = features[key]["shape"], features[key].get("names")
            names = names if isinstance(names, list) else []
            if len(shape) != 3:
                fail(path, f"features.{key}.shape: expected (height, width, 3), found {shape}")
            if len(names) == 3 and str(names[0]).startswith("channel"):
                c, h, w = shape
            else:
                h, w, c = shape
            if c != 3:
                fail(path, f"features.{key}.shape: expected 3 colour channels, found {shape} (names {names})")
            self.camera_hw[key] = (h, w)
        views = self.block.get("views") if isinstance(self.block.get("views"), dict) else {}
        self.view_of = {k: str(views.get(k) or _sanitize(k, IMAGES)) for k in self.cameras}
        if len(set(self.view_of.values())) != len(self.cameras):
            fail(path, f"features: cameras {self.cameras} map to repeated view names {list(self.view_of.values())}")

    def _read_numeric_features(self) -> None:
        """The numeric per-frame features and what they become: tracks, obs keys, or skipped."""
        path, features = self.info_path, self.features
        self.tracks: dict[str, tuple[str, str, int]] = {}  # view -> (tracks key, vis key, N)
        for key in features:
            if key.startswith(TRACKS):
                cam = IMAGES + key.removeprefix(TRACKS)
                vis_key = TRACKS_VIS + key.removeprefix(TRACKS)
                if cam not in self.view_of:
                    fail(path, f"features.{key}: tracks of camera {cam!r}, which is not a feature")
                if vis_key not in features:
                    fail(path, f"features.{key}: tracks without their visibility feature {vis_key!r}")
                n2, (n,) = features[key]["shape"][0], features[vis_key]["shape"][:1]
                if len(features[key]["shape"]) != 1 or n2 != 2 * n:
                    fail(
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
            fail(
                path,
                f"anytraj.state_layout: expected [[key, width], ...] summing to {STATE}'s {width}, found {layout!r}",
            )
        if ACTION in features and len(features[ACTION]["shape"]) != 1:
            fail(path, f"features.{ACTION}.shape: expected [A], found {features[ACTION]['shape']}")

    # -- meta/tasks.parquet ----------------------------------------------------------------------
    def _read_tasks(self) -> None:
        path = self.root / TASKS_PATH
        if not path.is_file():
            fail(path, "missing: a LeRobot v3.0 dataset folder holds meta/tasks.parquet (task_index -> task)")
        try:
            table = pq.read_table(path)
        except (pa.ArrowInvalid, OSError) as e:
            fail(path, f"not a readable parquet file ({e})")
        names = table.column_names
        text_col = "task" if "task" in names else "__index_level_0__" if "__index_level_0__" in names else None
        if text_col is None and table.schema.metadata and b"pandas" in table.schema.metadata:
            index_cols = json.loads(table.schema.metadata[b"pandas"]).get("index_columns", [])
            text_col = next((c for c in index_cols if isinstance(c, str) and c in names), None)
        if "task_index" not in names or text_col is None:
            fail(path, f"expected columns 'task_index' and the task text (the index, or 'task'), found {names}")
        self.tasks = dict(zip(table["task_index"].to_pylist(), map(str, table[text_col].to_pylist()), strict=True))

    # -- meta/episodes ---------------------------------------------------------------------------
    def _read_episodes(self) -> None:
        folder = self.root / EPISODES_DIR
        files = sorted(folder.glob("*/*.parquet"))
        if not files:
            fail(folder, "missing: no chunk-XXX/file-YYY.parquet of episode metadata")
        video_keys = [k for k in self.cameras if self.features[k]["dtype"] == "video"]
        required = ["episode_index", "length", "data/chunk_index", "data/file_index"]
        for key in video_keys:
            required += [f"videos/{key}/{c}" for c in ("chunk_index", "file_index", "from_timestamp", "to_timestamp")]
        rows: list[dict[str, Any]] = []
        for file in files:
            schema = read_schema(file)
            missing = [c for c in required if c not in schema.names]
            if missing:
                fail(file, f"missing column(s) {missing} (expected for every episode)")
            wanted = [c for c in schema.names if not c.startswith("stats/")]
            rows += pq.read_table(file, columns=wanted).to_pylist()
        rows.sort(key=lambda r: r["episode_index"])
        indices = [r["episode_index"] for r in rows]
        if indices != list(range(len(rows))):
            fail(folder, f"episode_index: expected 0..{len(rows) - 1} once each, found {indices[:10]}...")
        total = self.info.get("total_episodes")
        if total is not None and total != len(rows):
            fail(self.info_path, f"total_episodes is {total}, but {folder} describes {len(rows)} episodes")
        self.sources: list[Source] = []
        for r in rows:
            where = f"{folder} episode {r['episode_index']}"
            if not isinstance(r["length"], int) or r["length"] < 1:
                fail(where, f"length: expected at least 1 frame, found {r['length']!r}")
            if (
                "dataset_from_index" in r
                and "dataset_to_index" in r
                and r["dataset_to_index"] - r["dataset_from_index"] != r["length"]
            ):
                fail(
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
            self.sources.append(Source(r["episode_index"], r["length"], data, videos, r))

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
        by_file: dict[Path, list[Source]] = {}
        for src in self.sources:
            by_file.setdefault(src.data_file, []).append(src)
        for file, sources in by_file.items():
            if not file.is_file():
                fail(
                    file,
                    f"missing: data of episode(s) {[s.index for s in sources][:10]} (meta/episodes data/chunk_index, data/file_index)",
                )
            for src in sources:
                self.episode_rows(src)  # checks columns, sizes and rows

    def episode_rows(self, src: Source) -> dict[str, Any]:
        """The episode's frames of every numeric column as (T, D) numpy, checked; image columns as arrow."""
        table, by_episode = self._table(src.data_file)
        where = f"{src.data_file} episode {src.index}"
        indices = by_episode.get(src.index, np.zeros(0, dtype=np.int64))
        if len(indices) != src.length:
            fail(where, f"{len(indices)} rows, but meta/episodes gives length {src.length}")
        rows = table.take(pa.array(indices))
        frame_index = column_values(rows["frame_index"], 1, f"{where} column 'frame_index'")[:, 0]
        order = np.argsort(frame_index, kind="stable")
        if not np.array_equal(frame_index[order], np.arange(src.length)):
            fail(
                where,
                f"frame_index: expected 0..{src.length - 1} once each, found {np.sort(frame_index)[:8].tolist()}...",
            )
        rows = rows.take(pa.array(order))
        out: dict[str, Any] = {}
        for key in self.columns:
            if key in self.widths:
                out[key] = column_values(rows[key], self.widths[key], f"{where} column {key!r}")
            else:
                out[key] = rows[key]
        return out

    def _table(self, file: Path) -> tuple[pa.Table, dict[int, np.ndarray]]:
        """A data file's needed columns (the last one read is kept) and each episode's row indices."""
        if self._cached[0] != file:
            schema = read_schema(file)
            missing = [c for c in self.columns if c not in schema.names]
            if missing:
                fail(file, f"missing column(s) {missing}, declared as features in {INFO_PATH}")
            table = pq.read_table(file, columns=self.columns)
            episode = column_values(table["episode_index"], 1, f"{file} column 'episode_index'")[:, 0]
            order = np.argsort(episode, kind="stable")
            values, starts = np.unique(episode[order], return_index=True)
            rows = dict(zip(values.tolist(), np.split(order, starts[1:]), strict=True)) if len(order) else {}
            self._cached = (file, table, rows)
        return self._cached[1], self._cached[2]

    # -- videos: present, frame size, long enough ------------------------------------------------
    def _check_videos(self) -> None:
        needed: dict[tuple[str, Path], list[Source]] = {}
        for src in self.sources:
            for key, (file, _start) in src.videos.items():
                needed.setdefault((key, file), []).append(src)
        for (key, file), sources in needed.items():
            if not file.is_file():
                eps = [s.index for s in sources][:10]
                fail(file, f"missing: video of feature {key!r} for episode(s) {eps} (meta/episodes videos/{key}/...)")
            meta = video_meta(file)
            W, H = meta.get("size", (0, 0))
            h, w = self.camera_hw[key]
            if not (h <= H <= h + 1 and w <= W <= w + 1):  # yuv420p pads odd sizes by one pixel
                fail(file, f"frames are {H}x{W}, but {INFO_PATH} features.{key}.shape says {h}x{w}")
            duration = float(meta.get("duration") or 0.0)
            last = max(s.videos[key][1] + s.length for s in sources)
            if duration * self.fps < last - 1.5:  # ffmpeg reports the duration to 1/100 s
                fail(
                    file,
                    f"{duration:.2f} s long ({duration * self.fps:.0f} frames at {self.fps:g} fps), but "
                    f"episode(s) up to {sources[-1].index} need {last} frames (to_timestamp)",
                )


def _sanitize(name: str, prefix: str) -> str:
    """A feature key -> a native name: "observation.images.cam_high" -> "cam_high"."""
    name = name.removeprefix(prefix) if name.startswith(prefix) else name.removeprefix("observation.")
    name = re.sub(r"[^A-Za-z0-9_]", "_", name) or "camera"
    return name if name[0].isalpha() else f"cam_{name}"


def _valid_layout(layout: Any, width: int) -> bool:
    """info["anytraj"]["state_layout"]: [[key, width], ...] summing to observation.state's width."""
    if not isinstance(layout, list) or not all(isinstance(x, list) and len(x) == 2 for x in layout):
        return False
    return (
        all(isinstance(k, str) and isinstance(d, int) and d > 0 for k, d in layout)
        and sum(d for _, d in layout) == width
    )
