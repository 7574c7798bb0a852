"""Dataset interop commands: export-lerobot, import-lerobot (LeRobot v3.0 dataset folders), import-libero
(LIBERO's demonstration files)."""

from __future__ import annotations

import argparse
from pathlib import Path

from anytraj.cli.common import non_negative_int, positive_int


def cmd_export_lerobot(args: argparse.Namespace) -> int:
    from anytraj.interop.lerobot import VideoConfig, export_lerobot

    if args.tracks is not None and args.no_tracks:
        raise ValueError("--tracks and --no-tracks exclude each other")
    report = export_lerobot(
        args.dataset,
        args.out,
        tracks=args.tracks,
        with_tracks=not args.no_tracks,
        fps=args.fps,
        robot_type=args.robot_type,
        video=VideoConfig(crf=args.crf, pix_fmt=args.pix_fmt),
        overwrite=args.overwrite,
        progress=not args.quiet,
    )
    tracks = f", tracks of {', '.join(report.track_views)}" if report.track_views else ", no tracks"
    print(
        f"exported {report.episodes} episodes ({report.frames} frames at {report.fps} fps{tracks}) to {report.out} "
        f"(LeRobot v3.0: {report.data_files} data file(s), {report.video_files} video file(s))"
    )
    return 0


def cmd_import_lerobot(args: argparse.Namespace) -> int:
    from anytraj.interop.lerobot import import_lerobot

    report = import_lerobot(
        args.folder, args.out, tracks_out=args.tracks_out, overwrite=args.overwrite, progress=not args.quiet
    )
    print(
        f"imported {report.episodes} episodes ({report.frames} frames; {report.labeled} labeled, "
        f"{report.action_free} action-free; views {', '.join(report.views)}) into {report.out}"
    )
    if report.tracks is not None:
        print(f"tracks written to {report.tracks}")
    if report.skipped_features:
        print(f"skipped features (no native counterpart): {', '.join(report.skipped_features)}")
    return 0


def cmd_import_libero(args: argparse.Namespace) -> int:
    from anytraj.interop.libero import LiberoImportConfig, import_libero

    if args.out.exists() and not args.overwrite:
        raise FileExistsError(f"{args.out} exists; --overwrite replaces it")
    cfg = LiberoImportConfig(
        suite=args.suite,
        labeled_per_task=args.labeled_per_task,
        valid_fraction=args.valid_fraction,
        alignment=args.alignment,
        image_convention=args.image_convention,
    )
    summary = import_libero(args.source, args.out, cfg, progress=not args.quiet)
    splits = ", ".join(f"{k} {n}" for k, n in summary["splits"].items())
    print(
        f"imported {summary['tasks']} tasks, {summary['episodes']} episodes ({summary['frames']} frames, "
        f"{summary['alignment']} alignment; splits: {splits}) into {summary['dataset']}"
    )
    if summary["flipped"]:
        print(f"frames flipped upright (opengl convention) for {len(summary['flipped'])} task(s)")
    return 0


def _crf(text: str) -> int:
    value = non_negative_int(text)
    if value > 51:
        raise argparse.ArgumentTypeError(f"expected an integer in [0, 51], got {text!r}")
    return value


def add_parsers(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "export-lerobot", help="a dataset (+ its track sidecar) -> a LeRobot v3.0 dataset folder (parquet + mp4)"
    )
    p.add_argument("dataset", type=Path)
    p.add_argument("--out", type=Path, required=True, help="output folder, e.g. data/mw10_lerobot")
    p.add_argument(
        "--tracks", type=Path, default=None, help="track sidecar (default: DATASET's .tracks.h5 if it exists)"
    )
    p.add_argument("--no-tracks", action="store_true", help="export no track features")
    p.add_argument(
        "--fps", type=positive_int, default=None, help="frame rate (default: the simulator's control rate, else 10)"
    )
    p.add_argument("--robot-type", default=None, help="info.json robot_type (default: null)")
    p.add_argument("--crf", type=_crf, default=15, help="H.264 quality, 0 (best) .. 51 (default: %(default)s)")
    p.add_argument(
        "--pix-fmt",
        choices=["yuv420p", "yuv444p"],
        default="yuv420p",
        help="yuv420p plays everywhere (LeRobot's default); yuv444p keeps full colour resolution",
    )
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out folder")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_export_lerobot)

    p = sub.add_parser("import-lerobot", help="a LeRobot v3.0 dataset folder -> a dataset (+ its track sidecar)")
    p.add_argument("folder", type=Path)
    p.add_argument("--out", type=Path, required=True, help="output HDF5 file, e.g. data/lerobot.h5")
    p.add_argument(
        "--tracks-out", type=Path, default=None, help="sidecar for track features (default: OUT's .tracks.h5)"
    )
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out file (and its sidecar)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_import_lerobot)

    p = sub.add_parser("import-libero", help="LIBERO's <task>_demo.hdf5 files -> one dataset (upright, aligned, split)")
    p.add_argument("source", type=Path, help="a folder of LIBERO task files, or one file")
    p.add_argument("--out", type=Path, required=True, help="output HDF5 file, e.g. data/libero_goal.h5")
    p.add_argument(
        "--suite",
        default=None,
        help="libero_spatial, libero_object, libero_goal, libero_10 or "
        "libero_90 (recorded; checks the number of task files)",
    )
    p.add_argument(
        "--labeled-per-task",
        type=non_negative_int,
        default=10,
        help="action-labeled demonstrations per task, the first in file order (default: %(default)s)",
    )
    p.add_argument(
        "--valid-fraction",
        type=float,
        default=0.1,
        help="of each task's action-free demonstrations, the last fraction held out (default: %(default)s)",
    )
    p.add_argument(
        "--alignment",
        choices=["native", "as_stored"],
        default="native",
        help="native: frame t = the observation action t was chosen from (default); as_stored: LIBERO's pairs",
    )
    p.add_argument(
        "--image-convention",
        choices=["opengl", "opencv"],
        default=None,
        help="only for files without the attr macros_image_convention",
    )
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out file")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_import_libero)
