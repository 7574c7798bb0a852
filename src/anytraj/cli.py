"""The `anytraj` command line. Every sub-command only wraps the Python API."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def _add_task_args(p: argparse.ArgumentParser, default_suite: str | None = "mw3") -> None:
    p.add_argument(
        "--suite",
        default=default_suite,
        help="named task suite: mw3, mw10 or mt50 (default: %(default)s)",
    )
    p.add_argument("--tasks", default=None, help="comma-separated MT50 task names; overrides --suite")


def cmd_collect(args: argparse.Namespace) -> int:
    from anytraj.envs.collect import CollectConfig, collect
    from anytraj.envs.tasks import resolve_tasks

    cfg = CollectConfig(
        tasks=resolve_tasks(args.suite, args.tasks),
        episodes_per_task=args.episodes_per_task,
        labeled_per_task=args.labeled_per_task,
        valid_fraction=args.valid_fraction,
        image_size=args.image_size,
        seed=args.seed,
        max_steps=args.max_steps,
    )
    report = collect(args.out, cfg, workers=args.workers, progress=not args.quiet, overwrite=args.overwrite)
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


def cmd_tasks(args: argparse.Namespace) -> int:
    from anytraj.envs.tasks import INSTRUCTIONS, SUITES

    for name, tasks in SUITES.items():
        if name != "mt50":
            print(f"suite {name}: {', '.join(tasks)}")
    print("\nMT50 tasks and their instructions:")
    for task, text in INSTRUCTIONS.items():
        print(f"  {task:28s} {text}")
    return 0


def cmd_bench_collect(args: argparse.Namespace) -> int:
    from anytraj.envs.bench import bench_collect, write_collect_report

    result = bench_collect(
        tasks=args.tasks.split(",") if args.tasks else None,
        episodes_per_task=args.episodes_per_task,
        image_size=args.image_size,
        workers=args.workers,
    )
    text = write_collect_report(result, args.out, command=" ".join(["anytraj", *sys.argv[1:]]))
    print(text)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="anytraj",
        description="Any-point Trajectory Modeling: point tracks from videos -> track-guided robot policies.",
    )
    parser.add_argument("--version", action="version", version=f"anytraj {_version()}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("collect", help="roll out Meta-World's scripted experts into a dataset")
    _add_task_args(p)
    p.add_argument("--episodes-per-task", type=int, default=60)
    p.add_argument(
        "--labeled-per-task",
        type=int,
        default=10,
        help="first N episodes per task keep actions for training",
    )
    p.add_argument(
        "--valid-fraction",
        type=float,
        default=0.1,
        help="share of action-free episodes held out as 'valid'",
    )
    p.add_argument("--image-size", type=int, default=128)
    p.add_argument("--max-steps", type=int, default=500, help="episode horizon (Meta-World: 500)")
    p.add_argument("--out", type=Path, required=True, help="output HDF5 file, e.g. data/mw10.h5")
    p.add_argument("--workers", type=int, default=1, help="processes rolling out episodes")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out file")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_collect)

    p = sub.add_parser("info", help="validate a dataset and print its summary")
    p.add_argument("dataset", type=Path)
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(func=cmd_info)

    p = sub.add_parser("tasks", help="list suites, tasks and their language instructions")
    p.set_defaults(func=cmd_tasks)

    bench = sub.add_parser("bench", help="measure throughput and latency").add_subparsers(
        dest="bench", required=True, metavar="BENCH"
    )
    p = bench.add_parser("collect", help="collection throughput vs raw render rate")
    p.add_argument("--tasks", default="reach,drawer-close,button-press-topdown")
    p.add_argument("--episodes-per-task", type=int, default=3)
    p.add_argument("--image-size", type=int, default=128)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--out", type=Path, default=Path("docs/benchmarks/collect.md"))
    p.set_defaults(func=cmd_bench_collect)
    return parser


def _version() -> str:
    import anytraj

    return anytraj.__version__


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ValueError, FileExistsError, FileNotFoundError) as error:
        print(f"anytraj {args.command}: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("\ninterrupted; run the same command again to resume", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
