"""Camera frames <-> the mp4 files of a LeRobot folder: each episode is encoded to one H.264 segment,
segments are joined by stream copy into files of a bounded size, and frames are read back in order.
Image features (PNG/JPEG bytes in the data files) are decoded here too."""

from __future__ import annotations

import os
import subprocess
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from anytraj.interop.lerobot.layout import VIDEO_PATH, fail, next_file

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


# -- writing -----------------------------------------------------------------------------------


def encode_segment(frames: np.ndarray, path: Path, fps: int, video: VideoConfig) -> None:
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


def write_video_files(
    root: Path, key: str, segments: list[tuple[Path, int]], fps: int, max_bytes: float, chunks_size: int
) -> tuple[int, list[dict[str, Any]]]:
    """Join one video feature's episode segments ((file, frames), in episode order) into files of at
    most max_bytes (an episode is never split). Returns the number of files and, per episode, where
    it lies: its videos/<key>/{chunk_index, file_index, from_timestamp, to_timestamp} columns."""
    groups: list[list[int]] = [[]]
    size = 0
    for i, (seg, _T) in enumerate(segments):
        seg_size = seg.stat().st_size
        if groups[-1] and size + seg_size >= max_bytes:
            groups.append([])
            size = 0
        groups[-1].append(i)
        size += seg_size
    where: list[dict[str, Any]] = []
    chunk, file = 0, 0
    for g, members in enumerate(groups):
        if g:
            chunk, file = next_file(chunk, file, chunks_size)
        path = root / VIDEO_PATH.format(video_key=key, chunk_index=chunk, file_index=file)
        _concat([segments[i][0] for i in members], path)
        offset = 0
        for i in members:
            T = segments[i][1]
            where.append(
                {
                    f"videos/{key}/chunk_index": chunk,
                    f"videos/{key}/file_index": file,
                    f"videos/{key}/from_timestamp": offset / fps,
                    f"videos/{key}/to_timestamp": (offset + T) / fps,
                }
            )
            offset += T
    return len(groups), where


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


def _ffmpeg() -> str:
    import imageio_ffmpeg

    return imageio_ffmpeg.get_ffmpeg_exe()


# -- reading -----------------------------------------------------------------------------------


def video_meta(file: Path) -> dict[str, Any]:
    """What ffmpeg says of a video file (size, duration, ...), without decoding it."""
    import imageio.v2 as imageio

    try:
        reader = imageio.get_reader(file, format="FFMPEG")
        meta = reader.get_meta_data()
        reader.close()
    except Exception as e:  # imageio raises many kinds for unreadable files
        fail(file, f"cannot read as a video ({e})")
    return meta


class Frames:
    """Reads frames of the video files in order, reopening a file only to go back."""

    def __init__(self) -> None:
        self._open: dict[str, tuple[Path, Iterator[np.ndarray], Any, int]] = {}  # key -> (file, frames, reader, next)

    def read(self, key: str, file: Path, start: int, T: int, hw: tuple[int, int]) -> np.ndarray:
        """Frames [start, start + T) of the feature `key` in `file`, cropped to (h, w) (undoing the
        yuv420p padding of odd sizes): (T, h, w, 3) uint8."""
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
            fail(
                file,
                f"ends before frame {start + T - 1} (from_timestamp {start}..{start + T} frames) of feature {key!r}",
            )
        except Exception as e:
            reader.close()
            self._open.pop(key, None)
            fail(file, f"cannot decode feature {key!r} ({e})")
        self._open[key] = (file_, frames, reader, start + T)
        return out

    def close(self) -> None:
        for _, _, reader, _ in self._open.values():
            reader.close()
        self._open.clear()


def decode_image(value: Any, where: str) -> np.ndarray:
    """An image feature's value (a struct with PNG/JPEG bytes) -> (H, W, 3) uint8 RGB."""
    import cv2

    data = value.get("bytes") if isinstance(value, dict) else value
    if not isinstance(data, bytes):
        fail(where, "expected an image struct with PNG/JPEG 'bytes'")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        fail(where, "cannot decode the image bytes")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
