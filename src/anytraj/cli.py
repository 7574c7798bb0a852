"""The `anytraj` command line. Every sub-command only wraps the Python API."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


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
    text = write_collect_report(result, args.out, command=_command_line())
    print(text)
    return 0


def _command_line() -> str:
    """The command as typed, for the reports that record how they were made."""
    return " ".join(["anytraj", *sys.argv[1:]])


def _parse_params(items: list[str] | None) -> dict:
    """`--param win_size=21 --param strategy=chain` -> {"win_size": 21, "strategy": "chain"}."""
    params = {}
    for item in items or []:
        if "=" not in item:
            raise ValueError(f"--param {item!r}: expected NAME=VALUE")
        key, value = item.split("=", 1)
        try:
            params[key] = json.loads(value)
        except json.JSONDecodeError:
            params[key] = value
    return params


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
        tracker_params=_parse_params(args.param),
        views=args.views.split(",") if args.views else None,
        sampling=sampling,
        seed=args.seed,
    )
    out = annotate(
        args.dataset, cfg, out=args.out, workers=args.workers, progress=not args.quiet, overwrite=args.overwrite
    )
    print(f"tracks written to {out}")
    return 0


def cmd_import_videos(args: argparse.Namespace) -> int:
    from anytraj.data.video_import import import_videos

    n = import_videos(args.folder, args.out, image_size=args.image_size, view=args.view, max_frames=args.max_frames)
    print(f"imported {n} videos into {args.out} (action-free; annotate with --tracker lk)")
    return 0


def cmd_viz_tracks(args: argparse.Namespace) -> int:
    from anytraj.data.format import Dataset
    from anytraj.tracking.annotate import TrackSidecar, sidecar_path
    from anytraj.viz.tracks import filtering_figure, overlay_tracks, write_video

    with Dataset(args.dataset) as ds:
        demo = ds.resolve_name(args.episode)
        episode = ds.episode(demo, keys=[f"{args.view}_rgb"])
        with TrackSidecar(args.tracks or sidecar_path(args.dataset)) as sidecar:
            tracks, vis = sidecar.tracks(demo, args.view)
            group = sidecar.group(demo, args.view)
            grid, kept, queries = group["grid_queries"][()], group["kept"][()], group["queries"][()]
            query_frame = int(group.attrs["query_frame"])
    video = episode.obs[f"{args.view}_rgb"]
    keep = np.random.default_rng(0).permutation(tracks.shape[1])[: args.max_points]
    out = write_video(overlay_tracks(video, tracks[:, keep], vis[:, keep], tail=args.tail), args.out, fps=args.fps)
    print(f"overlay video: {out}")
    figure = Path(args.out).with_suffix(".filtering.png")
    filtering_figure(video[query_frame], grid[:, 1:], kept, queries[:, 1:], figure)
    print(f"point filtering figure (frame {query_frame}): {figure}")
    return 0


def cmd_bench_tracking(args: argparse.Namespace) -> int:
    from anytraj.tracking.bench import bench_tracking, write_tracking_report

    result = bench_tracking(args.dataset, episodes=args.episodes, grid=args.grid)
    print(write_tracking_report(result, args.out, command=_command_line()))
    return 0


def _train_config(args: argparse.Namespace, **fixed):
    """TrainConfig from the shared training flags; `fixed` adds per-command values (None = TrainConfig's default)."""
    from anytraj.training.config import TrainConfig

    values = {
        "out_dir": str(args.out),
        "epochs": args.epochs,
        "max_steps": args.max_steps,
        "batch_size": args.batch_size,
        "lr": args.lr,
        "precision": args.precision,
        "seed": args.seed,
        "num_workers": args.num_workers,
        "progress": not args.quiet,
        "tensorboard": not args.no_tensorboard,
        "wandb": args.wandb,
    }
    values.update(fixed)
    values = {k: v for k, v in values.items() if v is not None}
    return TrainConfig(**values)


def _add_train_args(p: argparse.ArgumentParser, lr: float, batch_size: int, epochs: int) -> None:
    p.add_argument("--out", type=Path, required=True, help="run folder: best/, last/, resume/, tb/")
    p.add_argument("--epochs", type=int, default=epochs)
    p.add_argument(
        "--max-steps", type=int, default=None, help="stop after this many optimizer steps (overrides --epochs)"
    )
    p.add_argument("--batch-size", type=int, default=batch_size, help="global batch over all processes")
    p.add_argument("--lr", type=float, default=lr)
    p.add_argument("--precision", choices=["auto", "fp32", "bf16"], default="auto")
    p.add_argument("--num-workers", type=int, default=0, help="DataLoader worker processes")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--resume", action="store_true", help="continue an interrupted run in --out exactly")
    p.add_argument("--no-tensorboard", action="store_true")
    p.add_argument("--wandb", action="store_true", help="also log to Weights & Biases (opt-in)")
    p.add_argument("--quiet", action="store_true")


def cmd_train_tracks(args: argparse.Namespace) -> int:
    from anytraj.training.track_transformer import train_track_transformer

    overrides = _parse_params(args.set)
    result = train_track_transformer(
        args.dataset,
        _train_config(args, warmup_epochs=args.warmup_epochs),
        preset=args.preset,
        model_overrides=overrides,
        max_train_episodes=args.max_train_episodes,
        views=args.views.split(",") if args.views else None,
        resume=args.resume,
    )
    print(f"trained {result.step} steps ({result.precision}); best: {result.best_path}; last: {result.last_path}")
    print(json.dumps({k: round(v, 5) for k, v in result.final_metrics.items()}))
    return 0


def cmd_eval_tracks(args: argparse.Namespace) -> int:
    from anytraj.data.format import Dataset
    from anytraj.evaluation.track_prediction import evaluate_track_model, format_track_errors
    from anytraj.text.encoder import TextEncoderConfig, embed_instructions
    from anytraj.training.track_transformer import load_track_transformer, split_demos

    model, meta = load_track_transformer(args.checkpoint)
    with Dataset(args.dataset) as ds:
        demos = split_demos(ds, args.split)[: args.max_episodes]
        instructions = sorted({str(ds.attrs(d)["instruction"]) for d in demos})
    embeddings = embed_instructions(instructions, TextEncoderConfig(**meta["text_encoder"]))
    views = args.views.split(",") if args.views else meta["dataset"]["views"]
    results = evaluate_track_model(model, args.dataset, demos, embeddings, views, stride=args.stride, seed=args.seed)
    print(f"{args.checkpoint} on {len(demos)} '{args.split}' episodes of {args.dataset}, views {', '.join(views)}")
    print(format_track_errors(results))
    if args.json:
        _write_json(
            args.json, {"checkpoint": str(args.checkpoint), "split": args.split, "views": views, "results": results}
        )
    if args.markdown:
        write_track_report(args, meta, demos, views, results)
    return 0


def write_track_report(args: argparse.Namespace, meta: dict, demos: list[str], views: list[str], results: dict) -> None:
    from datetime import date

    from anytraj.config_io import write_text_atomic
    from anytraj.evaluation.track_prediction import format_track_errors

    training = meta.get("training", {})
    lines = [
        "# Track transformer: predicted vs true tracks on held-out episodes",
        "",
        f"Command: `{_command_line()}`  ",
        f"Date: {date.today().isoformat()}  ",
        f"Checkpoint: `{args.checkpoint}` (preset `{meta.get('preset')}`, {training.get('step', '?')} steps, "
        f"trained on {meta['dataset']['train_episodes']} episodes of `{meta['dataset']['path']}`)  ",
        f"Evaluated on: {len(demos)} '{args.split}' episodes, views {', '.join(views)}, a query frame every "
        f"{args.stride} steps, 32 points visible at the query frame per window.",
        "",
        "Errors in pixels at 128 px over visible future steps: ADE = mean over the 15 predicted steps, FDE = the "
        "16th. 'stay' is the trivial predictor that every point stays where it is.",
        "",
        "```",
        format_track_errors(results),
        "```",
        "",
    ]
    write_text_atomic(args.markdown, "\n".join(lines))


def _write_json(path: Path, obj: dict) -> None:
    from anytraj.config_io import write_json_atomic

    write_json_atomic(path, obj)


def cmd_viz_predict(args: argparse.Namespace) -> int:
    from anytraj.viz.predictions import prediction_video

    out = prediction_video(args.checkpoint, args.dataset, args.episode, args.view, args.out, num_points=args.num_points)
    print(f"predicted (filled) vs true (hollow) tracks: {out}")
    return 0


def cmd_bench_tracks(args: argparse.Namespace) -> int:
    from anytraj.models.bench import bench_track_transformer, write_track_transformer_report

    result = bench_track_transformer(repeats=args.repeats)
    print(write_track_transformer_report(result, args.out, command=_command_line()))
    return 0


def cmd_train_policy(args: argparse.Namespace) -> int:
    from anytraj.training.policy import train_policy

    result = train_policy(
        args.dataset,
        _train_config(args, warmup_epochs=0.0, grad_clip=100.0, weight_decay=1e-4),
        tracks_ckpt=args.tracks_ckpt,
        preset=args.preset,
        bc=args.bc,
        labeled_per_task=args.labeled_per_task,
        model_overrides=_parse_params(args.set),
        resume=args.resume,
    )
    print(f"trained {result.step} steps ({result.precision}); policy: {result.last_path}")
    return 0


def cmd_eval(args: argparse.Namespace) -> int:
    from anytraj.envs.tasks import resolve_tasks
    from anytraj.evaluation.rollout import EvalConfig, evaluate, format_results, write_results

    cfg = EvalConfig(
        tasks=resolve_tasks(args.suite, args.tasks),
        episodes=args.episodes,
        seed=args.seed,
        horizon=args.horizon,
        videos=args.videos,
    )
    out = args.out or Path(args.checkpoint) / f"eval_seed{args.seed}.json"
    result = evaluate(
        args.checkpoint, cfg, workers=args.workers, video_dir=out.with_suffix("") if args.videos else None
    )
    print(
        f"{result['method']} policy {args.checkpoint}: {cfg.episodes} episodes per task, horizon {cfg.horizon}, seed {cfg.seed}"
    )
    print(format_results(result))
    print(f"results: {write_results(result, out)}")
    return 0


def cmd_eval_offline(args: argparse.Namespace) -> int:
    from anytraj.evaluation.policy_offline import format_offline_errors, offline_action_errors

    results = offline_action_errors(args.checkpoint, args.dataset, split=args.split, progress=not args.quiet)
    print(f"{args.checkpoint} on the '{args.split}' episodes of {args.dataset} (normalized action units)")
    print(format_offline_errors(results))
    if args.json:
        _write_json(args.json, {"checkpoint": str(args.checkpoint), "split": args.split, "errors": results})
    return 0


def cmd_bench_policy(args: argparse.Namespace) -> int:
    from anytraj.evaluation.bench_policy import bench_policy, write_policy_report

    result = bench_policy(repeats=args.repeats)
    print(write_policy_report(result, args.out, command=_command_line()))
    return 0


def cmd_benchmark(args: argparse.Namespace) -> int:
    from anytraj.benchmark.pipeline import benchmark_config, run_benchmark
    from anytraj.benchmark.report import format_table

    overrides = _parse_params(args.set)
    flags = {"suite": args.suite, "tasks": args.tasks, "seeds": args.seeds, "workers": args.workers}
    flags["dataset"] = str(args.dataset) if args.dataset else None
    flags["ablations"] = args.ablations.split(",") if args.ablations else None
    overrides.update({k: v for k, v in flags.items() if v is not None})
    if args.suite and not args.tasks:
        overrides["tasks"] = None  # a suite on the command line replaces the preset's task list
    cfg = benchmark_config(args.preset, **overrides)
    results = run_benchmark(cfg, args.out, command=_command_line(), progress=not args.quiet)
    if results and results["methods"]:
        print(format_table(results))
    print(f"report: {(Path(args.out) / 'report.html').resolve()}")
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

    p = sub.add_parser("annotate", help="point tracks for every episode and view, into DATASET's .tracks.h5 sidecar")
    p.add_argument("dataset", type=Path)
    p.add_argument("--tracker", default="sim", help="sim (exact, needs stored simulator state), lk, or cotracker")
    p.add_argument(
        "--param", action="append", metavar="NAME=VALUE", help="tracker parameter, repeatable (e.g. win_size=21)"
    )
    p.add_argument("--views", default=None, help="comma-separated views (default: all)")
    p.add_argument("--grid-size", type=int, default=20, help="n of the n x n grid sampled at a random frame")
    p.add_argument(
        "--variance-threshold",
        type=float,
        default=6e-4,
        help="drop grid points whose position variance is below (normalized^2)",
    )
    p.add_argument("--num-points", type=int, default=400, help="points resampled around the moving ones and tracked")
    p.add_argument("--noise-std", type=float, default=0.02, help="resampling noise, normalized units")
    p.add_argument("--out", type=Path, default=None, help="sidecar path (default: DATASET with .tracks.h5)")
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_annotate)

    p = sub.add_parser("import-videos", help="a folder of mp4 files (+ instruction sidecars) -> an action-free dataset")
    p.add_argument("folder", type=Path)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--image-size", type=int, default=128)
    p.add_argument("--view", default="agentview")
    p.add_argument("--max-frames", type=int, default=None)
    p.set_defaults(func=cmd_import_videos)

    p = sub.add_parser("train-tracks", help="pre-train the track transformer on an annotated dataset (all videos)")
    p.add_argument("dataset", type=Path)
    p.add_argument("--preset", default="small", help="small (CPU default) or paper")
    p.add_argument("--set", action="append", metavar="FIELD=VALUE", help="override a model config field, repeatable")
    p.add_argument(
        "--warmup-epochs", type=float, default=None, help="linear warm-up (default: TrainConfig's, the paper's 5)"
    )
    p.add_argument("--max-train-episodes", type=int, default=None, help="use only the first N training episodes")
    p.add_argument("--views", default=None, help="comma-separated views to train on (default: all)")
    _add_train_args(p, lr=1e-4, batch_size=64, epochs=10)
    p.set_defaults(func=cmd_train_tracks)

    p = sub.add_parser("eval-tracks", help="ADE/FDE of predicted tracks on held-out episodes vs 'points stay still'")
    p.add_argument("checkpoint", type=Path, help="a checkpoint folder, e.g. runs/tt/best")
    p.add_argument("dataset", type=Path)
    p.add_argument("--split", default="valid", help="valid (default), train, all, ...")
    p.add_argument("--views", default=None)
    p.add_argument("--stride", type=int, default=4, help="query frames this far apart")
    p.add_argument("--max-episodes", type=int, default=None)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", type=Path, default=None, help="also write the results as JSON")
    p.add_argument("--markdown", type=Path, default=None, help="also write a report with the command and date")
    p.set_defaults(func=cmd_eval_tracks)

    p = sub.add_parser(
        "train-policy", help="train a track-guided policy (ATM) or its BC baseline on the labeled episodes"
    )
    p.add_argument("dataset", type=Path)
    p.add_argument("--tracks-ckpt", type=Path, default=None, help="trained track transformer, e.g. runs/tt/best (ATM)")
    p.add_argument("--bc", action="store_true", help="the BC baseline: tracks zeroed, the instruction as input")
    p.add_argument("--labeled-per-task", type=int, default=10)
    p.add_argument("--preset", default="small", help="small (CPU default) or paper")
    p.add_argument(
        "--set", action="append", metavar="FIELD=VALUE", help="override a policy config field (e.g. track_length=8)"
    )
    _add_train_args(p, lr=5e-4, batch_size=64, epochs=20)
    p.set_defaults(func=cmd_train_policy)

    p = sub.add_parser(
        "eval-offline", help="a policy's action error vs the expert on held-out episodes (ATM: also with still tracks)"
    )
    p.add_argument("checkpoint", type=Path, help="a policy checkpoint folder, e.g. runs/atm/last")
    p.add_argument("dataset", type=Path)
    p.add_argument("--split", default="valid", help="valid (default: held-out action-free episodes), all, ...")
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_eval_offline)

    p = sub.add_parser(
        "benchmark", help="the paper's experiment end to end: collect, annotate, train, evaluate ATM vs BC, report"
    )
    p.add_argument("--out", type=Path, required=True, help="run folder (stages are cached and resumed there)")
    p.add_argument(
        "--preset", default="cpu", help="scale: cpu (default, fits 2 cores), demo (mw3, ~15 min), tiny, paper"
    )
    p.add_argument("--suite", default=None, help="mw3, mw10 or mt50 (default: the preset's)")
    p.add_argument("--tasks", default=None, help="comma-separated tasks instead of a suite")
    p.add_argument("--seeds", type=int, default=None, help="policy training + evaluation seeds")
    p.add_argument("--dataset", type=Path, default=None, help="use this (annotated) dataset instead of collecting")
    p.add_argument("--ablations", default=None, help="comma-separated: labeled, track_length, masking, fusion")
    p.add_argument("--workers", type=int, default=None, help="processes for collection, annotation and evaluation")
    p.add_argument(
        "--set", action="append", metavar="FIELD=VALUE", help="override a BenchmarkConfig field (e.g. eval_episodes=10)"
    )
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_benchmark)

    p = sub.add_parser("eval", help="closed-loop success rate of a policy in Meta-World")
    p.add_argument("checkpoint", type=Path, help="a policy checkpoint folder, e.g. runs/atm/last")
    _add_task_args(p, default_suite="mw10")
    p.add_argument("--episodes", type=int, default=20, help="episodes per task")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--horizon", type=int, default=200, help="steps per episode before it counts as a failure")
    p.add_argument("--workers", type=int, default=1)
    p.add_argument(
        "--videos", type=int, default=0, help="save this many rollout videos per task (with predicted tracks)"
    )
    p.add_argument("--out", type=Path, default=None, help="results JSON (default: CHECKPOINT/eval_seed<seed>.json)")
    p.set_defaults(func=cmd_eval)

    viz = sub.add_parser("viz", help="videos and figures").add_subparsers(dest="viz", required=True, metavar="VIZ")
    p = viz.add_parser("tracks", help="overlay an episode's tracks on its video (+ the point-filtering figure)")
    p.add_argument("dataset", type=Path)
    p.add_argument("--episode", default="0", help="episode index or demo name")
    p.add_argument("--view", default="agentview")
    p.add_argument("--tracks", type=Path, default=None, help="sidecar (default: DATASET's .tracks.h5)")
    p.add_argument("--out", type=Path, default=Path("tracks.mp4"))
    p.add_argument("--max-points", type=int, default=64, help="draw at most this many tracks")
    p.add_argument("--tail", type=int, default=8)
    p.add_argument("--fps", type=int, default=10)
    p.set_defaults(func=cmd_viz_tracks)
    p = viz.add_parser("predict", help="video of a track transformer's predicted vs true tracks on an episode")
    p.add_argument("checkpoint", type=Path)
    p.add_argument("dataset", type=Path)
    p.add_argument("--episode", default="0")
    p.add_argument("--view", default="agentview")
    p.add_argument("--num-points", type=int, default=32)
    p.add_argument("--out", type=Path, default=Path("predict.mp4"))
    p.set_defaults(func=cmd_viz_predict)

    bench = sub.add_parser("bench", help="measure throughput and latency").add_subparsers(
        dest="bench", required=True, metavar="BENCH"
    )
    p = bench.add_parser("collect", help="collection throughput vs raw render rate")
    p.add_argument("--tasks", default="reach,drawer-close,button-press-topdown")
    p.add_argument("--episodes-per-task", type=int, default=8)
    p.add_argument("--image-size", type=int, default=128)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--out", type=Path, default=Path("docs/benchmarks/collect.md"))
    p.set_defaults(func=cmd_bench_collect)
    p = bench.add_parser("tracking", help="lk (and cotracker) against exact sim tracks: TAP metrics, throughput")
    p.add_argument("--dataset", type=Path, default=Path("data/mw10.h5"))
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--grid", type=int, default=16)
    p.add_argument("--out", type=Path, default=Path("docs/benchmarks/tracking.md"))
    p.set_defaults(func=cmd_bench_tracking)
    p = bench.add_parser(
        "tracks", help="track transformer: params, FLOPs, latency (fp32/bf16, 1/2 views) vs matmul peak"
    )
    p.add_argument("--repeats", type=int, default=30)
    p.add_argument("--out", type=Path, default=Path("docs/benchmarks/track_transformer.md"))
    p.set_defaults(func=cmd_bench_tracks)
    p = bench.add_parser("policy", help="one control step split into track transformer, policy and env time")
    p.add_argument("--repeats", type=int, default=10)
    p.add_argument("--out", type=Path, default=Path("docs/benchmarks/policy.md"))
    p.set_defaults(func=cmd_bench_policy)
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
