"""Held-out action error of a policy (`anytraj eval-offline`): a cheap look inside the closed loop.

Meta-World's action-free episodes still store the expert's actions (for analysis only), so a
policy can be scored against the expert on episodes it never trained on, frame by frame, with
the same windows as in training (no augmentation). For an ATM policy the error is also measured
with its tracks replaced by "every point stays where it is" (the same grid, no motion): the gap
between the two says how much the policy's actions depend on the predicted motion.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader

from anytraj.data.format import Dataset
from anytraj.data.policy_windows import PolicyWindowConfig, PolicyWindowDataset, build_track_cache
from anytraj.evaluation.policy_runtime import load_policy
from anytraj.text.encoder import embed_instructions
from anytraj.training.track_transformer import split_demos


@torch.no_grad()
def offline_action_errors(
    policy_dir: str | Path, dataset: str | Path, split: str = "valid", batch_size: int = 64, progress: bool = False
) -> dict[str, dict[str, float]]:
    """{task | "all": {"mse": ..., "mse_static_tracks": ... (ATM only), "frames": n}}, MSE in normalized action units."""
    policy = load_policy(policy_dir)
    with Dataset(dataset) as ds:
        demos = split_demos(ds, split)
        if not demos:
            raise ValueError(f"{dataset}: split {split!r} is empty")
        instructions = sorted({str(ds.attrs(d)["instruction"]) for d in demos})
        task_of = {d: str(ds.attrs(d)["task"]) for d in demos}
    embeddings = embed_instructions(instructions, policy.text_cfg)
    cfg = policy.config
    cache = build_track_cache(policy.track_model, dataset, demos, policy.views, embeddings, cfg.num_points,
                              cfg.track_horizon, progress=progress)  # fmt: skip
    windows = PolicyWindowConfig(frame_history=cfg.frame_history, augment=False, color_jitter=False)
    data = PolicyWindowDataset(dataset, demos, policy.views, cache, embeddings, policy.action_norm,
                               policy.proprio_norm, windows, allow_action_free=True)  # fmt: skip
    variants = ["mse"] + ([] if policy.track_model is None else ["mse_static_tracks"])
    sq_err: dict[str, list[np.ndarray]] = {v: [] for v in variants}
    for batch in DataLoader(data, batch_size=batch_size, shuffle=False):
        for variant in variants:
            inputs = dict(batch)
            if variant == "mse_static_tracks":  # each point's track = its current position repeated
                inputs["tracks"] = batch["tracks"][..., :1, :].expand_as(batch["tracks"])
            with torch.autocast("cpu", dtype=torch.bfloat16):
                pred = policy.model.predict_actions(inputs)  # (B, F, A)
            # the window's newest frame is the one the closed loop acts on
            sq_err[variant].append((pred[:, -1].float() - batch["actions"][:, -1]).pow(2).mean(-1).numpy())
    tasks = np.array([task_of[d] for d, _ in data.samples])
    errors = {variant: np.concatenate(chunks) for variant, chunks in sq_err.items()}
    results = {}
    for task in [*sorted(set(tasks)), "all"]:
        rows = np.ones(len(tasks), bool) if task == "all" else tasks == task
        results[task] = {variant: float(e[rows].mean()) for variant, e in errors.items()}
        results[task]["frames"] = int(rows.sum())
    return results


def format_offline_errors(results: dict[str, dict[str, float]]) -> str:
    static = "mse_static_tracks" in results["all"]
    lines = [f"{'task':24s} {'frames':>7s} {'action MSE':>11s}" + (f" {'static tracks':>14s}" if static else "")]
    for task, r in results.items():
        line = f"{task:24s} {r['frames']:7d} {r['mse']:11.4f}"
        lines.append(line + (f" {r['mse_static_tracks']:14.4f}" if static else ""))
    return "\n".join(lines)
