"""Data commands: tasks, collect, info, annotate, import-videos, viz tracks."""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

from anytraj.cli.common import (
    add_backend_args,
    add_task_args,
    fraction,
    name_list,
    non_negative_float,
    non_negative_int,
    parse_params,
    positive_int,
    task_list,
)

VIEW_NAME = re.compile(r"[A-Za-z][A-Za-z0-9_]*")  # becomes the obs key <view>_rgb


def cmd_tasks(args: argparse.Namespace) -> int:
    from anytraj.envs import available_envs, env_spec

    if args.env is not None and args.env not in available_envs():
        raise ValueError(f"--env {args.env!r}: unknown simulator; expected one of {available_envs()}")
    for i, name in enumerate([args.env] if args.env else available_envs()):
        spec = env_spec(name)
        print(("\n" if i else "") + f"env {name}: {spec.description}")
        for suite, tasks in spec.suites.items():
            every = set(tasks) == set(spec.instructions)
            print(f"  suite {suite}: {f'all {len(tasks)} tasks' if every else ', '.join(tasks)}")
        print(f"  {spec.display_name} tasks and their instructions:")
        for task, text in spec.instructions.items():
            print(f"    {task:28s} {text}")
    return 0


def cmd_collect(args: argparse.Namespace) -> int:
    from anytraj.envs import available_envs, env_spec
    from anytraj.envs.collect import CollectConfig, collect

    if args.env not in available_envs():
        raise ValueError(f"--env {args.env!r}: unknown simulator; expected one of {available_envs()}")
    if args.suite is None and args.tasks is None:  # the chosen simulator's own default suite
        args.suite = env_spec(args.env).default_suite
    if args.labeled_per_task > args.episodes_per_task:
        raise ValueError(
            f"--labeled-per-task {args.labeled_per_task} exceeds --episodes-per-task {args.episodes_per_task}"
        )
    cfg = CollectConfig(
        tasks=task_list(args, args.env),
        episodes_per_task=args.episodes_per_task,
        labeled_per_task=args.labeled_per_task,
        valid_fraction=args.valid_fraction,
        image_size=args.image_size,
        seed=args.seed,
        max_steps=args.max_steps,
        env_name=args.env,
    )
    report = collect(
        args.out,
        cfg,
        workers=args.workers,
        progress=not args.quiet,
        overwrite=args.overwrite,
        backend=args.backend,
        ray_address=args.ray_address,
    )
    print(
        f"collected {report.episodes} episodes into {report.out} "
        f"({report.resumed_units} resumed from an earlier run); "
        f"{report.failed_attempts} expert rollouts failed and were retried with new seeds"
        + (f" {report.failed_by_task}" if report.failed_attempts else "")
    )
    print(f"{report.env_steps} env steps in {report.seconds:.1f} s ({report.steps_per_second:.1f} steps/s)")
    return 0


def cmd_info(args: argparse.Namespace) -> int:
    from anytraj.data.format import format_summary, summarize

    summary = summarize(args.dataset)
    if args.json:
        print(json.dumps(summary, indent=1, default=str))
    else:
        print(format_summary(summary))
    return 0


def cmd_annotate(args: argparse.Namespace) -> int:
    from anytraj.tracking.annotate import AnnotateConfig, annotate
    from anytraj.tracking.sampling import SamplingConfig

    sampling = SamplingConfig(
        grid_size=args.grid_size,
        variance_threshold=args.variance_threshold,
        num_points=args.num_points,
        noise_std=args.noise_std,
    )
    cfg = AnnotateConfig(
        tracker=args.tracker,
        tracker_params=parse_params(args.param),
        views=name_list(args.views, "--views"),
        sampling=sampling,
        seed=args.seed,
    )
    out = annotate(
        args.dataset,
        cfg,
        out=args.out,
        workers=args.workers,
        progress=not args.quiet,
        overwrite=args.overwrite,
        backend=args.backend,
        ray_address=args.ray_address,
    )
    print(f"tracks written to {out}")
    return 0


def cmd_import_videos(args: argparse.Namespace) -> int:
    from anytraj.data.video_import import import_videos

    if not VIEW_NAME.fullmatch(args.view) or args.view.endswith("_rgb"):
        raise ValueError(f"--view {args.view!r}: expected a camera name of letters, digits and '_', e.g. agentview")
    if not args.folder.is_dir():
        raise FileNotFoundError(f"{args.folder}: no such folder of videos")

    n = import_videos(args.folder, args.out, image_size=args.image_size, view=args.view, max_frames=args.max_frames)
    print(f"imported {n} videos into {args.out} (action-free; annotate with --tracker lk)")
    return 0


def cmd_viz_tracks(args: argparse.Namespace) -> int:
    from anytraj.viz.tracks import episode_track_video

    video, figure, query_frame = episode_track_video(
        args.dataset,
        args.episode,
        args.view,
        args.out,
        tracks=args.tracks,
        max_points=args.max_points,
        tail=args.tail,
        fps=args.fps,
    )
    print(f"overlay video: {video}")
    print(f"point filtering figure (frame {query_frame}): {figure}")
    return 0


def add_parsers(sub: argparse._SubParsersAction) -> None:
    from anytraj.envs import DEFAULT_ENV, available_envs, env_spec

    p = sub.add_parser("tasks", help="list every env's suites, tasks and their language instructions")
    p.add_argument("--env", default=None, help="only this simulator's (e.g. libero)")
    p.set_defaults(func=cmd_tasks)

    p = sub.add_parser("collect", help="roll out a simulator's scripted experts into a dataset")
    p.add_argument(
        "--env", default=DEFAULT_ENV, help=f"simulator: one of {', '.join(available_envs())} (default: %(default)s)"
    )
    defaults = ", ".join(f"{env}: {env_spec(env).default_suite}" for env in available_envs())
    add_task_args(p, default_suite=None, default_help=f"the simulator's own, {defaults}")
    p.add_argument("--episodes-per-task", type=positive_int, default=60)
    p.add_argument(
        "--labeled-per-task",
        type=non_negative_int,
        default=10,
        help="first N episodes per task keep actions for training",
    )
    p.add_argument(
        "--valid-fraction",
        type=fraction,
        default=0.1,
        help="share of action-free episodes held out as 'valid'",
    )
    p.add_argument("--image-size", type=positive_int, default=128)
    p.add_argument("--max-steps", type=positive_int, default=500, help="episode horizon (Meta-World: 500)")
    p.add_argument("--out", type=Path, required=True, help="output HDF5 file, e.g. data/mw10.h5")
    add_backend_args(p, "episodes to roll out")
    p.add_argument("--seed", type=non_negative_int, default=0)
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out file")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_collect)

    p = sub.add_parser("info", help="validate a dataset and print its summary")
    p.add_argument("dataset", type=Path)
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(func=cmd_info)

    p = sub.add_parser("annotate", help="point tracks for every episode and view, into DATASET's .tracks.h5 sidecar")
    p.add_argument("dataset", type=Path)
    p.add_argument("--tracker", default="sim", help="sim (exact, needs stored simulator state), lk, or cotracker")
    p.add_argument(
        "--param",
        action="append",
        metavar="NAME=VALUE",
        help="tracker parameter, repeatable (e.g. win_size=21 for lk; geometry=pixel for sim: the earlier geometry)",
    )
    p.add_argument("--views", default=None, help="comma-separated views (default: all)")
    p.add_argument("--grid-size", type=positive_int, default=20, help="n of the n x n grid sampled at a random frame")
    p.add_argument(
        "--variance-threshold",
        type=non_negative_float,
        default=6e-4,
        help="drop grid points whose position variance is below (normalized^2)",
    )
    p.add_argument(
        "--num-points", type=positive_int, default=400, help="points resampled around the moving ones and tracked"
    )
    p.add_argument("--noise-std", type=non_negative_float, default=0.02, help="resampling noise, normalized units")
    p.add_argument("--out", type=Path, default=None, help="sidecar path (default: DATASET with .tracks.h5)")
    add_backend_args(p, "episodes to track")
    p.add_argument("--seed", type=non_negative_int, default=0)
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_annotate)

    p = sub.add_parser("import-videos", help="a folder of mp4 files (+ instruction sidecars) -> an action-free dataset")
    p.add_argument("folder", type=Path)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--image-size", type=positive_int, default=128)
    p.add_argument("--view", default="agentview")
    p.add_argument("--max-frames", type=positive_int, default=None)
    p.set_defaults(func=cmd_import_videos)


def add_viz_parsers(viz: argparse._SubParsersAction) -> None:
    p = viz.add_parser("tracks", help="overlay an episode's tracks on its video (+ the point-filtering figure)")
    p.add_argument("dataset", type=Path)
    p.add_argument("--episode", default="0", help="episode index or demo name")
    p.add_argument("--view", default="agentview")
    p.add_argument("--tracks", type=Path, default=None, help="sidecar (default: DATASET's .tracks.h5)")
    p.add_argument("--out", type=Path, default=Path("tracks.mp4"))
    p.add_argument("--max-points", type=positive_int, default=64, help="draw at most this many tracks")
    p.add_argument("--tail", type=non_negative_int, default=8)
    p.add_argument("--fps", type=positive_int, default=10)
    p.set_defaults(func=cmd_viz_tracks)
