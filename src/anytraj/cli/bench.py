"""Measurement commands: bench collect | tracking | tracks | policy | training, and those the policy plug-ins register
(policies/bench_hooks.py); reports under docs/benchmarks/."""

from __future__ import annotations

import argparse
from pathlib import Path

from anytraj.cli.common import command_line, name_list, positive_int


def cmd_bench_collect(args: argparse.Namespace) -> int:
    from anytraj.envs import resolve_tasks
    from anytraj.envs.bench import bench_collect, write_collect_report

    result = bench_collect(
        tasks=resolve_tasks(tasks=name_list(args.tasks, "--tasks")),  # canonical names, checked before any rollout
        episodes_per_task=args.episodes_per_task,
        image_size=args.image_size,
        workers=args.workers,
    )
    print(write_collect_report(result, args.out, command=command_line(args.argv)))
    return 0


def cmd_bench_tracking(args: argparse.Namespace) -> int:
    from anytraj.tracking.bench import bench_tracking, write_tracking_report

    result = bench_tracking(args.dataset, episodes=args.episodes, grid=args.grid)
    print(write_tracking_report(result, args.out, command=command_line(args.argv)))
    return 0


def cmd_bench_tracks(args: argparse.Namespace) -> int:
    from anytraj.models.bench import bench_track_transformer, write_track_transformer_report

    result = bench_track_transformer(repeats=args.repeats)
    print(write_track_transformer_report(result, args.out, command=command_line(args.argv)))
    return 0


def cmd_bench_policy(args: argparse.Namespace) -> int:
    from anytraj.evaluation.bench_policy import bench_policy, write_policy_report
    from anytraj.policies.bench_hooks import bench_precisions

    precisions = bench_precisions(args.precisions, "bench policy")
    result = bench_policy(repeats=args.repeats, precisions=precisions)
    print(write_policy_report(result, args.out, command=command_line(args.argv)))
    return 0


def cmd_bench_training(args: argparse.Namespace) -> int:
    from anytraj.evaluation.bench_training import (
        bench_dataset,
        bench_training,
        benchable_models,
        default_models,
        write_training_report,
    )
    from anytraj.training.precision import cpu_has_native_bf16

    models = tuple(name_list(args.models, "--models")) if args.models else default_models()
    bad = sorted(set(models) - set(benchable_models()))
    if bad:
        raise SystemExit(f"anytraj bench training: --models takes {', '.join(benchable_models())}, got {bad}")
    if args.precision == "bf16" and not cpu_has_native_bf16():
        raise SystemExit("anytraj bench training: this CPU has no native bf16 (it would be emulated, ~10x slower)")
    if args.dataset is not None and not args.dataset.exists():
        raise SystemExit(f"anytraj bench training: --dataset {args.dataset} does not exist")
    dataset = args.dataset or bench_dataset(args.data_dir)
    result = bench_training(dataset, models, steps=args.steps, num_workers=args.num_workers, precision=args.precision)
    print(write_training_report(result, args.out, command=command_line(args.argv)))
    return 0


def add_parsers(sub: argparse._SubParsersAction) -> None:
    bench = sub.add_parser("bench", help="measure throughput and latency").add_subparsers(
        dest="bench", required=True, metavar="BENCH"
    )
    p = bench.add_parser("collect", help="collection throughput vs raw render rate")
    p.add_argument("--tasks", default="reach,drawer-close,button-press-topdown")
    p.add_argument("--episodes-per-task", type=positive_int, default=8)
    p.add_argument("--image-size", type=positive_int, default=128)
    p.add_argument("--workers", type=positive_int, default=2)
    p.add_argument("--out", type=Path, default=Path("docs/benchmarks/collect.md"))
    p.set_defaults(func=cmd_bench_collect)

    p = bench.add_parser("tracking", help="lk (and cotracker) against exact sim tracks: TAP metrics, throughput")
    p.add_argument("--dataset", type=Path, default=Path("data/mw10.h5"))
    p.add_argument("--episodes", type=positive_int, default=20)
    p.add_argument("--grid", type=positive_int, default=16)
    p.add_argument("--out", type=Path, default=Path("docs/benchmarks/tracking.md"))
    p.set_defaults(func=cmd_bench_tracking)

    p = bench.add_parser(
        "tracks", help="track transformer: params, FLOPs, latency (fp32/bf16, 1/2 views) vs matmul peak"
    )
    p.add_argument("--repeats", type=positive_int, default=30)
    p.add_argument("--out", type=Path, default=Path("docs/benchmarks/track_transformer.md"))
    p.set_defaults(func=cmd_bench_tracks)

    p = bench.add_parser(
        "policy", help="one control step split into track transformer, policy and env time (ATM, BC, DP, ATM-DP)"
    )
    p.add_argument("--repeats", type=positive_int, default=20)
    p.add_argument(
        "--precisions", default=None, help="fp32,bf16 (default: bf16 too only where the CPU computes it natively)"
    )
    p.add_argument("--out", type=Path, default=Path("docs/benchmarks/policy.md"))
    p.set_defaults(func=cmd_bench_policy)

    p = bench.add_parser(
        "training", help="training samples/s of the small ATM, BC and track transformer: data, compute, loop, MFU"
    )
    p.add_argument(
        "--dataset",
        type=Path,
        default=None,
        help="a dataset with a tracks sidecar (default: a small one made once under --data-dir)",
    )
    p.add_argument("--data-dir", type=Path, default=Path("runs/bench_training"))
    p.add_argument(
        "--models",
        default=None,
        help="policies (those needing no upstream stage but the track transformer) and/or "
        "track_transformer (default: the benchmark's default methods and the track transformer)",
    )
    p.add_argument("--steps", type=positive_int, default=8, help="timed steps per measurement")
    p.add_argument("--num-workers", type=int, default=0, help="DataLoader workers (0: load in the main process)")
    p.add_argument("--precision", choices=("fp32", "bf16"), default="fp32")
    p.add_argument("--out", type=Path, default=Path("docs/benchmarks/training.md"))
    p.set_defaults(func=cmd_bench_training)

    from anytraj.policies.bench_hooks import bench_commands

    for command in bench_commands().values():  # a plug-in's own report (e.g. UniPi's computation table)
        p = bench.add_parser(command.name, help=command.help)
        command.add_arguments(p)
        p.set_defaults(func=command.run)
