"""Training commands: train-tracks, train-policy."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from anytraj.cli.common import (
    add_train_args,
    name_list,
    non_negative_float,
    parse_params,
    positive_int,
    train_flags,
)


def check_track_training(args: argparse.Namespace, views: list[str] | None, overrides: dict) -> None:
    """Before train-tracks writes anything: the dataset, its sidecar (structure and every value the
    training reads), the views, the preset and the model fields."""
    from anytraj.data.format import Dataset
    from anytraj.data.splits import split_demos
    from anytraj.data.tracks_sidecar import TrackSidecar, sidecar_path
    from anytraj.models.configuration_track_transformer import PRESETS, TrackTransformerConfig, config_from_preset

    with Dataset(args.dataset) as ds, TrackSidecar(sidecar_path(args.dataset), ds) as sidecar:
        views = views or ds.views()
        unknown = [v for v in views if v not in sidecar.views]
        if unknown:
            raise ValueError(f"--views: {sidecar.path} holds no tracks for {unknown}; it has {sidecar.views}")
        demos = split_demos(ds, "train")[: args.max_train_episodes]
        demos += ds.mask("valid") if "valid" in ds.splits() else []
        sidecar.check_values(demos, views)
        image_size = ds.image_size(views, demos)  # square frames of one size, or refused naming the episode
    patch = {**PRESETS.get(args.preset, {}), **overrides}.get("patch_size", TrackTransformerConfig.patch_size)
    if isinstance(patch, int) and patch > 0 and image_size % patch:
        raise ValueError(
            f"{args.dataset} obs/{views[0]}_rgb: frames are {image_size} px, expected a multiple of the track "
            f"transformer's patch_size {patch} (--preset {args.preset} / --set patch_size=...)"
        )
    try:  # text_dim: MiniLM's; the text encoder is loaded only once training starts
        config_from_preset(args.preset, **{"image_size": image_size, "text_dim": 384, **overrides})
    except (TypeError, ValueError) as e:
        raise ValueError(f"--preset {args.preset} / --set: {e}") from e


def cmd_train_tracks(args: argparse.Namespace) -> int:
    from anytraj.models.training_track_transformer import track_train_config, train_track_transformer

    overrides = parse_params(args.set, "--set")
    views = name_list(args.views, "--views")
    if not args.resume:  # a resumed run reuses what it was started with
        check_track_training(args, views, overrides)
    result = train_track_transformer(
        args.dataset,
        track_train_config(args.out, warmup_epochs=args.warmup_epochs, **train_flags(args)),
        preset=args.preset,
        model_overrides=overrides,
        max_train_episodes=args.max_train_episodes,
        views=views,
        resume=args.resume,
    )
    print(f"trained {result.step} steps ({result.precision}); best: {result.best_path}; last: {result.last_path}")
    print(json.dumps({k: round(v, 5) for k, v in result.final_metrics.items()}))
    return 0


def policy_name(args: argparse.Namespace) -> str:
    """--policy NAME, or a registered shorthand flag for it (BC's --bc), else the default policy."""
    from anytraj.policies import default_policy, policy_shorthands

    flag = getattr(args, "policy_shorthand", None)
    if flag is not None:
        name = policy_shorthands()[flag]
        if args.policy not in (None, name):
            raise ValueError(f"--{flag} means --policy {name}, but --policy {args.policy} was given; pass one of them")
        return name
    return args.policy or default_policy()


def upstream_checkpoints(args: argparse.Namespace) -> dict[str, Path]:
    """--upstream KIND=PATH (repeatable) plus --tracks-ckpt PATH, i.e. --upstream track_transformer=PATH."""
    upstream: dict[str, Path] = {}
    for item in args.upstream or []:
        kind, sep, path = item.partition("=")
        if not (sep and kind and path):
            raise ValueError(f"--upstream {item!r}: expected KIND=PATH, e.g. track_transformer=runs/tt/best")
        if kind in upstream and upstream[kind] != Path(path):
            raise ValueError(f"--upstream names {kind} twice: {upstream[kind]} and {path}")
        upstream[kind] = Path(path)
    if args.tracks_ckpt is not None:
        known = upstream.get("track_transformer")
        if known is not None and known != args.tracks_ckpt:
            raise ValueError(
                f"--tracks-ckpt {args.tracks_ckpt} and --upstream track_transformer={known} disagree; pass one"
            )
        upstream["track_transformer"] = args.tracks_ckpt
    from anytraj.training.checkpoint import CheckpointError, check_folder

    for kind, path in upstream.items():  # contradictions first, then what exists
        try:
            check_folder(path)
        except CheckpointError as e:
            tracks = kind == "track_transformer" and path == args.tracks_ckpt
            raise CheckpointError(f"{'--tracks-ckpt' if tracks else f'--upstream {kind}='}: {e}") from None
    return upstream


def cmd_train_policy(args: argparse.Namespace) -> int:
    from anytraj.policies import policy_train_config, train_policy

    name = policy_name(args)
    result = train_policy(
        name,
        args.dataset,
        policy_train_config(args.out, name, **train_flags(args)),
        upstream=upstream_checkpoints(args) or None,
        preset=args.preset,
        labeled_per_task=args.labeled_per_task,
        overrides=parse_params(args.set, "--set"),
        resume=args.resume,
        valid_split=args.valid_split,
    )
    chosen = result.last_path if result.best_path is None else result.best_path
    stop = f", stopped early after {result.epochs:g} epochs" if result.stopped_early else ""
    print(f"trained {name}: {result.step} steps ({result.precision}){stop}; policy: {chosen}")
    if result.best_path is not None:
        print(f"held-out action MSE of {chosen.name}/: {result.best_metric:.5f}; last: {result.last_path}")
    return 0


def add_parsers(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train-tracks", help="pre-train the track transformer on an annotated dataset (all videos)")
    p.add_argument("dataset", type=Path)
    p.add_argument("--preset", default="small", help="small (CPU default) or paper")
    p.add_argument("--set", action="append", metavar="FIELD=VALUE", help="override a model config field, repeatable")
    p.add_argument(
        "--warmup-epochs",
        type=non_negative_float,
        default=None,
        help="linear warm-up (default: {track_train.warmup_epochs})",
    )
    p.add_argument(
        "--max-train-episodes", type=positive_int, default=None, help="use only the first N training episodes"
    )
    p.add_argument("--views", default=None, help="comma-separated views to train on (default: all)")
    add_train_args(p, defaults="track_train")
    p.set_defaults(func=cmd_train_tracks)

    p = sub.add_parser("train-policy", help="train a policy (ATM, its BC baseline, ...) on the labeled episodes")
    p.add_argument("dataset", type=Path)
    p.add_argument(
        "--policy",
        default=None,
        metavar="NAME",
        help="registered policy: one of {policies} (default: {default_policy})",
    )
    from anytraj.policies import policy_shorthands, policy_spec

    for flag, name in policy_shorthands().items():  # e.g. --bc, declared by the plug-in
        description = policy_spec(name).description
        p.add_argument(
            f"--{flag}",
            action="store_const",
            const=flag,
            dest="policy_shorthand",
            help=f"shorthand for --policy {name} ({description})",
        )
    p.add_argument(
        "--tracks-ckpt",
        type=Path,
        default=None,
        help="trained track transformer, e.g. runs/tt/best (ATM); = --upstream track_transformer=PATH",
    )
    p.add_argument(
        "--upstream",
        action="append",
        metavar="KIND=PATH",
        help="checkpoint of a stage the policy needs, repeatable (e.g. track_transformer=runs/tt/best)",
    )
    p.add_argument("--labeled-per-task", type=positive_int, default=10)
    p.add_argument(
        "--valid-split",
        default=None,
        metavar="SPLIT",
        help="validate every epoch by the held-out action error on this split's episodes (e.g. valid), keep "
        "the best checkpoint in best/ and allow --early-stop-patience (default: none, last/ is the policy)",
    )
    p.add_argument("--preset", default="small", help="small (CPU default) or paper")
    p.add_argument(
        "--set", action="append", metavar="FIELD=VALUE", help="override a policy config field (e.g. track_length=8)"
    )
    add_train_args(p, defaults="policy_train")
    p.set_defaults(func=cmd_train_policy)
