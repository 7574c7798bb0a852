"""`anytraj import-videos`: a folder of mp4 files -> an action-free native dataset.

Layout of the folder (one sidecar per video, same stem):

    videos/
      pour_0.mp4
      pour_0.json      {"instruction": "pour the water into the cup", "task": "pour"}
      wipe_3.mp4
      wipe_3.txt       wipe the table            (plain text: the instruction; task = the stem
                                                  without a trailing _<number>)

Frames are resized to `image_size` (square, after a centre crop to the shorter side) and stored
as `obs/<view>_rgb`; episodes have no actions (has_actions=False) and no simulator state, so
they are tracked with `--tracker lk` (or `cotracker`).
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import cv2
import numpy as np
from tqdm.auto import tqdm

from anytraj.data.format import DatasetWriter, Episode


def read_sidecar(video: Path) -> tuple[str, str]:
    """(instruction, task) for one video from its .json or .txt sidecar."""
    default_task = re.sub(r"_\d+$", "", video.stem)
    json_path, txt_path = video.with_suffix(".json"), video.with_suffix(".txt")
    if json_path.exists():
        try:
            meta = json.loads(json_path.read_text())
        except json.JSONDecodeError as error:
            raise ValueError(f"{json_path}: not valid JSON ({error})") from error
        if (
            not isinstance(meta, dict)
            or not isinstance(meta.get("instruction"), str)
            or not meta["instruction"].strip()
        ):
            raise ValueError(f'{json_path}: expected an object with a non-empty "instruction" string')
        return meta["instruction"].strip(), str(meta.get("task", default_task))
    if txt_path.exists():
        text = txt_path.read_text().strip()
        if not text:
            raise ValueError(f"{txt_path}: empty; expected the instruction as text")
        return text, default_task
    raise ValueError(f"{video}: no instruction sidecar; expected {json_path.name} or {txt_path.name} beside it")


def read_video(path: Path, image_size: int, max_frames: int | None = None) -> np.ndarray:
    """(T, S, S, 3) uint8 RGB frames, centre-cropped to a square and resized."""
    import imageio.v3 as iio

    frames = []
    try:
        for frame in iio.imiter(path, plugin="FFMPEG"):
            h, w = frame.shape[:2]
            s = min(h, w)
            crop = frame[(h - s) // 2 : (h - s) // 2 + s, (w - s) // 2 : (w - s) // 2 + s, :3]
            frames.append(cv2.resize(crop, (image_size, image_size), interpolation=cv2.INTER_AREA))
            if max_frames and len(frames) >= max_frames:
                break
    except Exception as error:  # imageio raises many kinds for unreadable files
        raise ValueError(f"{path}: cannot read as a video ({error})") from error
    if not frames:
        raise ValueError(f"{path}: the video has no frames")
    return np.stack(frames).astype(np.uint8)


def import_videos(
    folder: str | Path,
    out: str | Path,
    image_size: int = 128,
    view: str = "agentview",
    max_frames: int | None = None,
    progress: bool = True,
) -> int:
    """Write every `*.mp4` of `folder` (sorted by name) as one action-free episode; returns the count."""
    folder = Path(folder)
    videos = sorted(folder.glob("*.mp4"))
    if not videos:
        raise ValueError(f"{folder}: no .mp4 files found")
    metas = [read_sidecar(v) for v in videos]  # every sidecar is checked before anything is written
    env_args = {"env_name": "video", "type": "video", "source": str(folder), "image_size": image_size}
    with DatasetWriter(out, env_args=env_args) as writer:
        names = []
        for video, (instruction, task) in tqdm(
            list(zip(videos, metas, strict=True)), desc="import", unit="video", disable=not progress
        ):
            frames = read_video(video, image_size, max_frames)
            episode = Episode(
                obs={f"{view}_rgb": frames},
                actions=None,
                instruction=instruction,
                task=task,
                seed=-1,
                success=True,
                has_actions=False,
                sim_attrs={"source_video": video.name},
            )
            names.append(writer.add(episode))
        writer.set_mask("action_free", names)
        writer.set_mask("train", names)
    return len(videos)
