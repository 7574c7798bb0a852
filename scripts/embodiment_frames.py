"""One picture of what each embodiment's videos look like: the same frame (by fraction of the episode)
of the first episode of each dataset, both views, labelled with the dataset's task.

    python scripts/embodiment_frames.py docs/results/cross_embodiment_gripper/embodiments.png \
        runs/xemb/data/Lift-UR5e.h5 runs/xemb/data/Lift-Panda.h5 runs/xemb_gripper/data/Lift-GripperOnly.h5
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from anytraj.data.format import Dataset

LABEL_PX = 16  # the strip above each dataset's frames that names it


def frames_of(path: Path, fraction: float) -> tuple[str, list[np.ndarray]]:
    """(the first episode's task, its frame at `fraction` of its length in every view)."""
    with Dataset(path) as ds:
        demo = ds.demo_names[0]
        views = ds.views()
        episode = ds.episode(demo, keys=[f"{v}_rgb" for v in views])
        t = int(fraction * (ds.length(demo) - 1))
        return str(ds.attrs(demo)["task"]), [episode.obs[f"{v}_rgb"][t] for v in views]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path, help="the PNG to write")
    parser.add_argument("datasets", type=Path, nargs="+")
    parser.add_argument("--fraction", type=float, default=0.5, help="where in the episode (0: first frame)")
    parser.add_argument("--scale", type=int, default=2, help="pixels per frame pixel")
    args = parser.parse_args()
    for path in args.datasets:
        if not path.is_file():
            parser.error(f"{path}: no such dataset")
    columns = [frames_of(path, args.fraction) for path in args.datasets]  # read everything before writing
    size = columns[0][1][0].shape[0] * args.scale
    rows = max(len(frames) for _, frames in columns)
    sheet = Image.new("RGB", (size * len(columns), LABEL_PX + size * rows), "black")
    draw = ImageDraw.Draw(sheet)
    for i, (task, frames) in enumerate(columns):
        draw.text((i * size + 4, 2), task, fill="white")
        for j, frame in enumerate(frames):
            sheet.paste(Image.fromarray(frame).resize((size, size), Image.NEAREST), (i * size, LABEL_PX + j * size))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_name(f".{args.out.name}.tmp.png")
    sheet.save(tmp)
    tmp.replace(args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
