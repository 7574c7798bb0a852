"""Evaluation commands: eval, eval-offline, eval-tracks, viz predict, viz attention."""

from __future__ import annotations

import argparse
from pathlib import Path

from anytraj.cli.common import (
    add_backend_args,
    add_task_args,
    command_line,
    name_list,
    non_negative_int,
    positive_int,
    task_list,
    write_json,
)


def cmd_eval(args: argparse.Namespace) -> int:
    from anytraj.envs import env_name_of, resolve_tasks
    from anytraj.evaluation.rollout import EvalConfig, evaluate, format_results, write_results
    from anytraj.training.checkpoint import CheckpointError, read_config

    meta = read_config(args.checkpoint)
    if not isinstance(meta.get("env", {}), dict):
        raise CheckpointError(f"{Path(args.checkpoint) / 'config.json'}: env: expected an object")
    env_name = env_name_of(meta.get("env", {}))
    if args.suite is None and args.tasks is None:
        trained = meta.get("dataset", {}).get("tasks")
        if not trained:
            raise ValueError(f"{args.checkpoint} records no training tasks; pass --suite or --tasks")
        tasks = resolve_tasks(tasks=trained, env_name=env_name)
        print(f"tasks: the {len(tasks)} the policy was trained on ({', '.join(tasks)})")
    else:
        tasks = task_list(args, env_name)
    cfg = EvalConfig(tasks=tasks, episodes=args.episodes, seed=args.seed, horizon=args.horizon, videos=args.videos)
    out = args.out or Path(args.checkpoint) / f"eval_seed{args.seed}.json"
    result = evaluate(
        args.checkpoint,
        cfg,
        workers=args.workers,
        video_dir=out.with_suffix("") if args.videos else None,
        backend=args.backend,
        ray_address=args.ray_address,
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
        write_json(args.json, {"checkpoint": str(args.checkpoint), "split": args.split, "errors": results})
    return 0


def cmd_eval_tracks(args: argparse.Namespace) -> int:
    from anytraj.atomic import write_text_atomic
    from anytraj.models.evaluation_track_transformer import (
        evaluate_checkpoint,
        format_track_errors,
        track_report_markdown,
    )

    evaluation = evaluate_checkpoint(
        args.checkpoint,
        args.dataset,
        split=args.split,
        stride=args.stride,
        views=name_list(args.views, "--views"),
        max_episodes=args.max_episodes,
        seed=args.seed,
    )
    views = evaluation["views"]
    print(
        f"{args.checkpoint} on {evaluation['episodes']} '{args.split}' episodes of {args.dataset}, "
        f"views {', '.join(views)}"
    )
    print(format_track_errors(evaluation["results"]))
    if args.json:
        write_json(args.json, {key: evaluation[key] for key in ("checkpoint", "split", "views", "results")})
    if args.markdown:
        write_text_atomic(args.markdown, track_report_markdown(evaluation, command_line(args.argv), args.stride))
    return 0


def cmd_viz_predict(args: argparse.Namespace) -> int:
    from anytraj.viz.predictions import prediction_video

    out = prediction_video(args.checkpoint, args.dataset, args.episode, args.view, args.out, num_points=args.num_points)
    print(f"predicted (filled) vs true (hollow) tracks: {out}")
    return 0


def frame_index(text: str) -> int | list[int] | None:
    """`--frame 12` -> 12; `--frame 4,12,20` -> [4, 12, 20] (a row each); `--frame all` -> None (every frame)."""
    if text == "all":
        return None
    try:
        frames = [non_negative_int(part) for part in text.split(",")]
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(
            f"expected a frame index >= 0, indices like 4,12,20, or 'all', got {text!r}"
        ) from None
    return frames[0] if len(frames) == 1 else frames


def cmd_viz_attention(args: argparse.Namespace) -> int:
    from anytraj.viz.attention import attention_figure

    out = args.out or Path("attention.mp4" if args.frame is None else "attention.png")
    path, what = attention_figure(
        args.checkpoint,
        args.dataset,
        args.episode,
        out,
        view=args.view,
        frame=args.frame,
        layer=args.layer,
        point=args.point,
        num_points=args.num_points,
        grid=args.grid,
    )
    print(f"attention of the track tokens on the image patches ({what}): {path}")
    return 0


def add_parsers(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("eval", help="closed-loop success rate of a policy in the env it was trained in")
    p.add_argument("checkpoint", type=Path, help="a policy checkpoint folder, e.g. runs/atm/last")
    add_task_args(p, default_suite=None, default_help="the tasks the policy was trained on")
    p.add_argument("--episodes", type=positive_int, default=20, help="episodes per task")
    p.add_argument("--seed", type=non_negative_int, default=0)
    p.add_argument("--horizon", type=positive_int, default=200, help="steps per episode before it counts as a failure")
    add_backend_args(p, "episodes to roll out")
    p.add_argument(
        "--videos",
        type=non_negative_int,
        default=0,
        help="save this many rollout videos per task (with predicted tracks)",
    )
    p.add_argument("--out", type=Path, default=None, help="results JSON (default: CHECKPOINT/eval_seed<seed>.json)")
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser(
        "eval-offline", help="a policy's action error vs the expert on held-out episodes (ATM: also with still tracks)"
    )
    p.add_argument("checkpoint", type=Path, help="a policy checkpoint folder, e.g. runs/atm/last")
    p.add_argument("dataset", type=Path)
    p.add_argument("--split", default="valid", help="valid (default: held-out action-free episodes), all, ...")
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_eval_offline)

    p = sub.add_parser("eval-tracks", help="ADE/FDE of predicted tracks on held-out episodes vs 'points stay still'")
    p.add_argument("checkpoint", type=Path, help="a checkpoint folder, e.g. runs/tt/best")
    p.add_argument("dataset", type=Path)
    p.add_argument("--split", default="valid", help="valid (default), train, all, ...")
    p.add_argument("--views", default=None)
    p.add_argument("--stride", type=positive_int, default=4, help="query frames this far apart")
    p.add_argument("--max-episodes", type=positive_int, default=None)
    p.add_argument("--seed", type=non_negative_int, default=0)
    p.add_argument("--json", type=Path, default=None, help="also write the results as JSON")
    p.add_argument("--markdown", type=Path, default=None, help="also write a report with the command and date")
    p.set_defaults(func=cmd_eval_tracks)


def add_viz_parsers(viz: argparse._SubParsersAction) -> None:
    p = viz.add_parser("predict", help="video of a track transformer's predicted vs true tracks on an episode")
    p.add_argument("checkpoint", type=Path)
    p.add_argument("dataset", type=Path)
    p.add_argument("--episode", default="0")
    p.add_argument("--view", default="agentview")
    p.add_argument("--num-points", type=positive_int, default=32)
    p.add_argument("--out", type=Path, default=Path("predict.mp4"))
    p.set_defaults(func=cmd_viz_predict)

    p = viz.add_parser("attention", help="a track transformer's attention from the track tokens to the image patches")
    p.add_argument("checkpoint", type=Path)
    p.add_argument("dataset", type=Path)
    p.add_argument("--episode", default="0", help="episode index or demo name")
    p.add_argument("--view", default=None, help="one view (default: every view the model was trained on, side by side)")
    p.add_argument(
        "--frame",
        type=frame_index,
        default=0,
        help="frame index, several (4,12,20: a row each), or 'all' for an MP4 of every frame",
    )
    p.add_argument("--layer", type=positive_int, default=None, help="transformer layer, from 1 (default: the last)")
    p.add_argument(
        "--point",
        type=non_negative_int,
        default=None,
        help="show query point K's attention alone (default: the mean over all points)",
    )
    p.add_argument("--num-points", type=positive_int, default=32, help="query points per view")
    p.add_argument(
        "--grid",
        action="store_true",
        help="query the policy's fixed grid (default: annotated points, the grid when there is no sidecar)",
    )
    p.add_argument("--out", type=Path, default=None, help="PNG, or MP4 with --frame all (default: attention.png/.mp4)")
    p.set_defaults(func=cmd_viz_attention)
