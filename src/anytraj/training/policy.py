"""Train a track-guided policy (ATM) or its BC baseline (`anytraj train-policy`).

Only action-labeled episodes are used: per task the first `labeled_per_task` of the dataset's
`labeled` split. The run folder holds everything `anytraj.load_policy` needs: the policy
checkpoints (best/last, with normalization and the env description in config.json) and a copy
of the frozen track transformer under `track_transformer/`.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch

from anytraj.data.format import Dataset
from anytraj.data.policy_windows import (
    PROPRIO_KEYS,
    Normalizer,
    PolicyWindowConfig,
    PolicyWindowDataset,
    build_track_cache,
    proprio_of,
)
from anytraj.models.configuration_track_policy import TrackPolicyConfig, policy_config_from_preset
from anytraj.models.modeling_track_policy import TrackPolicy
from anytraj.text.encoder import TextEncoderConfig, embed_instructions
from anytraj.training.checkpoint import register_model
from anytraj.training.config import TrainConfig
from anytraj.training.loop import TrainResult, train

MODEL_TYPE = "track_policy"
TRACK_MODEL_DIR = "track_transformer"
register_model(MODEL_TYPE, TrackPolicyConfig, TrackPolicy)


def labeled_demos(ds: Dataset, labeled_per_task: int | None) -> list[str]:
    """The first `labeled_per_task` action-labeled episodes of every task, in dataset order."""
    if "labeled" in ds.splits():
        labeled = ds.mask("labeled")
    else:
        labeled = [d for d in ds.demo_names if ds.attrs(d)["has_actions"]]
    per_task: dict[str, list[str]] = {}
    for demo in labeled:
        per_task.setdefault(str(ds.attrs(demo)["task"]), []).append(demo)
    if labeled_per_task is not None:
        short = {t: len(d) for t, d in per_task.items() if len(d) < labeled_per_task}
        if short:
            raise ValueError(f"{ds.path}: fewer than {labeled_per_task} labeled episodes for {short}")
    return [d for demos in per_task.values() for d in demos[:labeled_per_task]]


def train_policy(
    dataset: str | Path,
    train_cfg: TrainConfig,
    tracks_ckpt: str | Path | None,
    preset: str = "small",
    bc: bool = False,
    labeled_per_task: int | None = 10,
    model_overrides: dict[str, Any] | None = None,
    window_cfg: PolicyWindowConfig | None = None,
    text_cfg: TextEncoderConfig | None = None,
    resume: bool = False,
    on_step: Any = None,
) -> TrainResult:
    from anytraj.training.track_transformer import load_track_transformer

    dataset, out = Path(dataset), Path(train_cfg.out_dir)
    if not bc and tracks_ckpt is None:
        raise ValueError("an ATM policy needs --tracks-ckpt (a trained track transformer); use --bc for the baseline")
    text_cfg = text_cfg or TextEncoderConfig()
    with Dataset(dataset) as ds:
        demos = labeled_demos(ds, labeled_per_task)
        views = ds.views()
        env_args = ds.env_args
        tasks = sorted({str(ds.attrs(d)["task"]) for d in demos})
        instructions = sorted({str(ds.attrs(d)["instruction"]) for d in demos})
        episodes = [ds.episode(d, keys=list(PROPRIO_KEYS)) for d in demos]  # actions + proprio, no images
        actions = np.concatenate([ep.actions for ep in episodes])
        proprio = np.concatenate([proprio_of(ep.obs) for ep in episodes])
        image_size = ds.episode(demos[0], keys=[f"{views[0]}_rgb"]).obs[f"{views[0]}_rgb"].shape[1]
    out.mkdir(parents=True, exist_ok=True)
    embeddings = embed_instructions(instructions, text_cfg, cache_path=out / "text_cache.json")

    track_model, track_meta = None, None
    if not bc:
        track_model, track_meta = load_track_transformer(tracks_ckpt)
        if track_meta["dataset"]["views"] != views:
            raise ValueError(
                f"track transformer {tracks_ckpt} was trained on views {track_meta['dataset']['views']}, the dataset has {views}"
            )
        target = out / TRACK_MODEL_DIR
        if not target.exists():  # the run folder carries its own copy: it must not depend on runs elsewhere
            tmp = out / f".{TRACK_MODEL_DIR}.tmp"
            shutil.rmtree(tmp, ignore_errors=True)
            shutil.copytree(tracks_ckpt, tmp)
            tmp.rename(target)
    horizon = track_model.config.horizon if track_model is not None else 16
    num_points = 32
    overrides = {"image_size": image_size, "num_views": len(views), "proprio_dim": proprio.shape[1],
                 "action_dim": actions.shape[1], "text_dim": len(next(iter(embeddings.values()))),
                 "num_points": num_points, "track_horizon": horizon, "bc_mode": bc, **(model_overrides or {})}  # fmt: skip
    policy_cfg = policy_config_from_preset(preset, **overrides)
    window_cfg = window_cfg or PolicyWindowConfig(frame_history=policy_cfg.frame_history, seed=train_cfg.seed)
    action_norm, proprio_norm = Normalizer.fit(actions), Normalizer.fit(proprio)
    cache = build_track_cache(
        track_model, dataset, demos, views, embeddings, num_points, horizon, progress=train_cfg.progress
    )
    train_set = PolicyWindowDataset(dataset, demos, views, cache, embeddings, action_norm, proprio_norm, window_cfg)
    torch.manual_seed(train_cfg.seed)  # same seed, same initial weights
    model = TrackPolicy(policy_cfg)
    extra = {
        "method": "bc" if bc else "atm",
        "preset": preset,
        "normalization": {
            "actions": action_norm.to_dict(),
            "proprio": proprio_norm.to_dict(),
            "proprio_keys": list(PROPRIO_KEYS),
        },
        "track_transformer": None if bc else f"../{TRACK_MODEL_DIR}",
        "track_transformer_source": None if bc else str(tracks_ckpt),
        "views": views,
        "env": json.loads(json.dumps(env_args)),
        "dataset": {"path": str(dataset), "tasks": tasks, "labeled_per_task": labeled_per_task, "episodes": len(demos)},
        "text_encoder": asdict(text_cfg),
        "window": asdict(window_cfg),
    }
    # The paper keeps the last policy checkpoint: BC validation loss is a poor guide to success.
    return train(model, train_set, None, train_cfg, checkpoint_extra=extra, resume=resume, on_step=on_step)
