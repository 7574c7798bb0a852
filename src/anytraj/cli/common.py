"""What several command groups share: the task and training flags, NAME=VALUE parsing, the help
formatter and the command line as typed."""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

from anytraj.argtypes import command_line as command_line
from anytraj.argtypes import fraction as fraction
from anytraj.argtypes import non_negative_float as non_negative_float
from anytraj.argtypes import non_negative_int as non_negative_int
from anytraj.argtypes import positive_float as positive_float
from anytraj.argtypes import positive_int as positive_int
from anytraj.argtypes import positive_int_list as positive_int_list


def _default_policy() -> str:
    from anytraj.policies import default_policy

    return default_policy()


def _policies() -> str:
    from anytraj.policies import available_policies

    return ", ".join(available_policies())


def _track_train_defaults() -> Any:
    from anytraj.models.training_track_transformer import track_train_config

    return track_train_config("")


def _policy_train_defaults() -> Any:
    from anytraj.policies import policy_train_config

    return policy_train_config("")


def _policy_recipes() -> str:
    from anytraj.policies import available_policies, policy_spec

    own = {name: policy_spec(name).training for name in available_policies()}
    return ", ".join(f"{name} {recipe['lr']}" for name, recipe in own.items() if "lr" in recipe) or "none"


def _benchmark_methods() -> str:
    from anytraj.benchmark.config import BenchmarkConfig

    return ",".join(BenchmarkConfig().methods)


# `{name}` in a help string is filled from here when help is shown (e.g. `{policies}`, or
# `{track_train.lr}`: a field of the TrainConfig `anytraj train-tracks` starts from), so building the
# parser, which every command does, imports neither torch nor the policy registry.
HELP_FIELDS: dict[str, Callable[[], Any]] = {
    "policies": _policies,
    "default_policy": _default_policy,
    "track_train": _track_train_defaults,
    "policy_train": _policy_train_defaults,
    "policy_recipes": _policy_recipes,
    "benchmark_methods": _benchmark_methods,
}


class _HelpFields(dict):
    def __missing__(self, key: str) -> Any:
        value = self[key] = HELP_FIELDS[key]()
        return value


class HelpFormatter(argparse.HelpFormatter):
    """argparse's formatter, with the `{name}` fields of HELP_FIELDS filled in help strings."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = super()._get_help_string(action)
        return text.format_map(_HelpFields()) if text and "{" in text else text


class Parser(argparse.ArgumentParser):
    """The parser of `anytraj` and, through `add_subparsers`, of every sub-command."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message: str) -> None:  # type: ignore[override]
        """A bad command line: one line on stderr (the usage is one `--help` away), exit code 2."""
        self.exit(2, f"{self.prog}: error: {message} (see `{self.prog} --help`)\n")


def name_list(text: str | None, flag: str) -> list[str] | None:
    """`--views a,b` -> ["a", "b"]; None stays None; an empty name or a name given twice is refused
    (`--views ""` must not silently mean "all")."""
    if text is None:
        return None
    names = [n.strip() for n in text.split(",")]
    if not all(names):
        raise ValueError(f"{flag} {text!r}: expected comma-separated names, found an empty one")
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise ValueError(f"{flag} {text!r} names {twice} more than once")
    return names


def task_list(args: argparse.Namespace, env_name: str) -> list[str]:
    """`--suite` / `--tasks` as validated task names (`--tasks ""` or `--tasks ,` is refused, not read as
    "no task list given")."""
    from anytraj.envs import resolve_tasks

    tasks = name_list(args.tasks, "--tasks")
    return resolve_tasks(args.suite, tasks, env_name=env_name)


def add_task_args(p: argparse.ArgumentParser, default_suite: str | None, default_help: str = "") -> None:
    """`--suite NAME` / `--tasks a,b,c`, resolved by `anytraj.envs.resolve_tasks`."""
    from anytraj.envs import available_envs, env_spec

    suites = "; ".join(f"{env}: {', '.join(env_spec(env).suites)}" for env in available_envs())
    p.add_argument(
        "--suite",
        default=default_suite,
        help=f"named task suite ({suites}) (default: {default_help or '%(default)s'})",
    )
    p.add_argument("--tasks", default=None, help="comma-separated task names (see `anytraj tasks`); overrides --suite")


def add_backend_args(p: argparse.ArgumentParser, unit: str) -> None:
    """`--workers N`, `--backend local|ray`, `--ray-address ADDR` (see `anytraj.workers.map_unordered`)."""
    from anytraj.workers import BACKENDS

    p.add_argument(
        "--workers",
        type=positive_int,
        default=1,
        help=f"how many {unit} at a time: local processes, or Ray tasks in flight",
    )
    p.add_argument(
        "--backend",
        choices=BACKENDS,
        default="local",
        help="local: processes on this machine; ray: one Ray task per episode, on a Ray instance of --workers "
        "CPUs started for the command, or on the cluster at --ray-address (default: %(default)s)",
    )
    p.add_argument(
        "--ray-address",
        default=None,
        help="with --backend ray: the cluster to run on ('auto': the one `ray start` runs on this machine; "
        "host:port; default: $RAY_ADDRESS, else a new local instance)",
    )


def parse_params(items: list[str] | None, flag: str = "--param") -> dict[str, Any]:
    """`--param win_size=21 --param strategy=chain` -> {"win_size": 21, "strategy": "chain"} (values as JSON, else text)."""
    params = {}
    for item in items or []:
        if "=" not in item or not item.split("=", 1)[0].strip():
            raise ValueError(f"{flag} {item!r}: expected NAME=VALUE")
        key, value = item.split("=", 1)
        if key in params:
            raise ValueError(f"{flag} {key}: given twice")
        try:
            params[key] = json.loads(value)
        except json.JSONDecodeError:
            params[key] = value
    return params


def add_train_args(p: argparse.ArgumentParser, defaults: str) -> None:
    """The training flags; each defaults to None, which keeps the value of the command's training
    config (`defaults` names it in HELP_FIELDS, so --help shows the effective values)."""

    def default(field: str) -> str:
        return f"(default: {{{defaults}.{field}}})"  # e.g. "(default: {track_train.lr})", filled on --help

    p.add_argument("--out", type=Path, required=True, help="run folder: best/, last/, resume/, tb/")
    p.add_argument(
        "--epochs", type=positive_int, default=None, help=f"passes over the training set {default('epochs')}"
    )
    p.add_argument(
        "--max-steps", type=positive_int, default=None, help="stop after this many optimizer steps (overrides --epochs)"
    )
    p.add_argument(
        "--batch-size", type=positive_int, default=None, help=f"global batch over all processes {default('batch_size')}"
    )
    own = "; a method's own recipe first: {policy_recipes}" if defaults == "policy_train" else ""
    p.add_argument("--lr", type=positive_float, default=None, help=f"AdamW peak learning rate {default('lr')}{own}")
    p.add_argument(
        "--precision",
        choices=["auto", "fp32", "bf16"],
        default=None,
        help=f"auto: bf16 where it measures faster, else fp32; ANYTRAJ_TRAINING_PRECISION fixes auto {default('precision')}",
    )
    p.add_argument(
        "--num-workers",
        type=non_negative_int,
        default=None,
        help=f"DataLoader worker processes {default('num_workers')}",
    )
    p.add_argument(
        "--seed", type=non_negative_int, default=None, help=f"initial weights, sample order, dropout {default('seed')}"
    )
    p.add_argument(
        "--early-stop-patience",
        type=positive_int,
        default=None,
        help="stop once this many validations in a row have not improved the validation loss by "
        "--early-stop-min-delta; --epochs becomes a cap (default: off)",
    )
    p.add_argument(
        "--early-stop-min-delta",
        type=non_negative_float,
        default=None,
        help=f"the relative improvement that counts {default('early_stop_min_delta')}",
    )
    p.add_argument(
        "--select-on",
        default=None,
        metavar="METRIC",
        help="the validation metric best/ and early stopping go by, lower is better (e.g. track_loss for the "
        f"track transformer) {default('select_on')}",
    )
    p.add_argument(
        "--snapshot-epochs",
        type=positive_int_list,
        default=None,
        metavar="E,E,...",
        help="also keep the weights at the end of these epochs as epoch_NNNN/ beside best/ and last/, e.g. 2,8,25: "
        "a learning curve from one run (each folder loads and evaluates like last/) (default: none)",
    )
    p.add_argument("--resume", action="store_true", help="continue an interrupted run in --out exactly")
    p.add_argument("--no-tensorboard", action="store_true")
    p.add_argument("--wandb", action="store_true", help="also log to Weights & Biases (opt-in)")
    p.add_argument("--quiet", action="store_true")


def train_flags(args: argparse.Namespace) -> dict[str, Any]:
    """The training flags as TrainConfig fields; None keeps the command's default."""
    return {
        "epochs": args.epochs,
        "max_steps": args.max_steps,
        "batch_size": args.batch_size,
        "lr": args.lr,
        "precision": args.precision,
        "seed": args.seed,
        "num_workers": args.num_workers,
        "early_stop_patience": args.early_stop_patience,
        "early_stop_min_delta": args.early_stop_min_delta,
        "select_on": args.select_on,
        "snapshot_epochs": None if args.snapshot_epochs is None else tuple(sorted(args.snapshot_epochs)),
        "progress": not args.quiet,
        "tensorboard": not args.no_tensorboard,
        "wandb": args.wandb,
    }


def write_json(path: Path, obj: dict) -> None:
    from anytraj.atomic import write_json_atomic

    write_json_atomic(path, obj)
