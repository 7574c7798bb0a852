"""Held-out action error of a policy (`anytraj eval-offline`): a cheap look inside the closed loop.

Meta-World's action-free episodes still store the expert's actions (for analysis only), so a
policy can be scored against the expert on episodes it never trained on, frame by frame. Each
policy computes its per-frame errors (`Policy.offline_errors`: by default a replay of the stored
observations through `reset` + `select_action`; ATM batches its training windows and also
reports the error with its tracks replaced by "every point stays where it is", whose gap to the
plain error says how much its actions depend on the predicted motion).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from anytraj.data.format import Dataset
from anytraj.data.policy_windows import Normalizer
from anytraj.data.splits import split_demos
from anytraj.policies import load_policy


@torch.no_grad()
def offline_action_errors(
    policy_dir: str | Path, dataset: str | Path, split: str = "valid", progress: bool = False
) -> dict[str, dict[str, float]]:
    """{task | "all": {"mse": ..., other variants of the policy (ATM: "mse_static_tracks"), "mse_mean_action",
    "frames": n}}, MSE in normalized action units. "mse_mean_action" always predicts the training data's mean
    action on the same frames: the bar a policy must clear to have learned anything (a baseline's health check)."""
    policy = load_policy(policy_dir)
    with Dataset(dataset) as ds:
        demos = split_demos(ds, split)
    if not demos:
        raise ValueError(f"{dataset}: split {split!r} is empty")
    errors, frame_tasks = policy.offline_errors(Path(dataset), demos, progress=progress)
    constant = _mean_action_errors(policy.action_norm, dataset, demos)
    if len(constant) == len(frame_tasks):  # every frame of every demo, in order: how every policy scores them
        errors = {**errors, "mse_mean_action": constant}
    tasks = np.asarray(frame_tasks)
    results = {}
    for task in [*sorted(set(frame_tasks)), "all"]:
        rows = np.ones(len(tasks), bool) if task == "all" else tasks == task
        results[task] = {variant: float(e[rows].mean()) for variant, e in errors.items()}
        results[task]["frames"] = int(rows.sum())
    return results


def _mean_action_errors(action_norm: Normalizer, dataset: str | Path, demos: list[str]) -> np.ndarray:
    """(N,) per-frame squared error of the constant training-mean action (0 once normalized), demo by demo."""
    with Dataset(dataset) as ds:
        targets = [action_norm.normalize(ds.episode(d, keys=[]).actions) for d in demos]  # (T, A) each
    return np.concatenate([(t**2).mean(-1) for t in targets]) if targets else np.zeros(0)


def format_offline_errors(results: dict[str, dict[str, float]]) -> str:
    variants = [k for k in results["all"] if k not in ("mse", "frames")]
    lines = [f"{'task':24s} {'frames':>7s} {'action MSE':>11s}" + "".join(f" {v:>18s}" for v in variants)]
    for task, r in results.items():
        line = f"{task:24s} {r['frames']:7d} {r['mse']:11.4f}"
        lines.append(line + "".join(f" {r[v]:18.4f}" for v in variants))
    return "\n".join(lines)
