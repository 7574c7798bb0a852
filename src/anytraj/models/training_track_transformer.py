"""Train and load the track transformer on an annotated dataset (`anytraj train-tracks`).

Every episode's video is used, action-free ones included (that is the point of ATM); the
dataset's `valid` split is held out for the best-checkpoint choice and for `eval-tracks`.
"""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch

from anytraj.data.format import Dataset
from anytraj.data.splits import split_demos
from anytraj.data.track_windows import TrackWindowDataset, WindowConfig
from anytraj.models import TRACK_TRANSFORMER_TYPE, TrackTransformer
from anytraj.models.configuration_track_transformer import config_from_preset
from anytraj.text.encoder import TextEncoderConfig, embed_instructions
from anytraj.training.checkpoint import load_checkpoint, removed_on_failure
from anytraj.training.config import TrainConfig
from anytraj.training.loop import TrainResult, train
from anytraj.training.rng import preserved_global_state

MODEL_TYPE = TRACK_TRANSFORMER_TYPE

# Track transformer training defaults (paper appendix: AdamW, lr 1e-4, 5 warm-up epochs, clip 10; the
# TrainConfig defaults) for `anytraj train-tracks`; the benchmark's scale presets set their own lengths.
TRACK_TRAIN_DEFAULTS: dict[str, Any] = {"lr": 1e-4, "batch_size": 64, "epochs": 10}


def track_train_config(out_dir: str | Path, **values: Any) -> TrainConfig:
    """TrainConfig with the track transformer defaults; `values` (None = keep the default) override them."""
    return TrainConfig(
        out_dir=str(out_dir), **{**TRACK_TRAIN_DEFAULTS, **{k: v for k, v in values.items() if v is not None}}
    )


def train_track_transformer(
    dataset: str | Path,
    train_cfg: TrainConfig,
    preset: str = "small",
    model_overrides: dict[str, Any] | None = None,
    window_cfg: WindowConfig | None = None,
    text_cfg: TextEncoderConfig | None = None,
    views: list[str] | None = None,
    tracks: str | Path | None = None,
    max_train_episodes: int | None = None,
    resume: bool = False,
    on_step: Any = None,
    tasks: list[str] | None = None,
) -> TrainResult:
    """Fit a track transformer; checkpoints land in `train_cfg.out_dir` ("best", "last"). With `tasks`,
    only those tasks' videos train and validate it (e.g. one arm's, in a dataset of two)."""
    with removed_on_failure(train_cfg.out_dir):  # a failed run leaves no half-made run folder behind
        model, train_set, valid_set, extra = prepare_track_training(
            dataset, train_cfg, preset, model_overrides, window_cfg, text_cfg, views, tracks, max_train_episodes, tasks
        )
        return train(model, train_set, valid_set, train_cfg, checkpoint_extra=extra, resume=resume, on_step=on_step)


def prepare_track_training(
    dataset: str | Path,
    train_cfg: TrainConfig,
    preset: str = "small",
    model_overrides: dict[str, Any] | None = None,
    window_cfg: WindowConfig | None = None,
    text_cfg: TextEncoderConfig | None = None,
    views: list[str] | None = None,
    tracks: str | Path | None = None,
    max_train_episodes: int | None = None,
    tasks: list[str] | None = None,
) -> tuple[TrackTransformer, TrackWindowDataset, TrackWindowDataset | None, dict[str, Any]]:
    """(the untrained model, its training and validation windows, the checkpoint's extra config) of
    `train_track_transformer`, which trains them (and `anytraj bench training`, which times them)."""
    dataset = Path(dataset)
    text_cfg = text_cfg or TextEncoderConfig()
    with Dataset(dataset) as ds:
        train_demos = split_demos(ds, "train")
        valid_demos = ds.mask("valid") if "valid" in ds.splits() else []
        if tasks is not None:
            keep = set(tasks)
            train_demos = [d for d in train_demos if ds.attrs(d)["task"] in keep]
            valid_demos = [d for d in valid_demos if ds.attrs(d)["task"] in keep]
            if not train_demos:
                raise ValueError(f"{dataset}: no training videos of the tasks {sorted(keep)}")
        train_demos = train_demos[:max_train_episodes]
        instructions = sorted({str(ds.attrs(d)["instruction"]) for d in ds.demo_names})
        views = views or ds.views()
        image_size = ds.image_size(views, train_demos + valid_demos)  # square, one size, or refused
    out = Path(train_cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    embeddings = embed_instructions(instructions, text_cfg, cache_path=out / "text_cache.json")
    text_dim = len(next(iter(embeddings.values())))
    model_cfg = config_from_preset(preset, image_size=image_size, text_dim=text_dim, **(model_overrides or {}))
    window_cfg = window_cfg or WindowConfig(
        num_points=model_cfg.num_points, horizon=model_cfg.horizon, augment=True, seed=train_cfg.seed
    )
    if (window_cfg.num_points, window_cfg.horizon) != (model_cfg.num_points, model_cfg.horizon):
        raise ValueError(f"window {window_cfg} does not match the model's num_points/horizon")
    train_set = TrackWindowDataset(dataset, train_demos, embeddings, window_cfg, views=views, tracks=tracks)
    valid_set = None
    if valid_demos:
        valid_window = WindowConfig(**{**asdict(window_cfg), "augment": False})
        valid_set = TrackWindowDataset(dataset, valid_demos, embeddings, valid_window, views=views, tracks=tracks)
    with preserved_global_state():  # the caller's RNG is left as it was
        torch.manual_seed(train_cfg.seed)  # same seed, same initial weights
        model = TrackTransformer(model_cfg)
    extra = {
        "preset": preset,
        "dataset": {
            "path": str(dataset),
            "views": views,
            "image_size": image_size,
            "train_episodes": len(train_demos),
            "valid_episodes": len(valid_demos),
            "tasks": sorted(set(train_set.tasks.values())),
        },
        "text_encoder": asdict(text_cfg),
        "window": asdict(window_cfg),
        "train": train_cfg.to_dict(),
    }
    return model, train_set, valid_set, extra


def load_track_transformer(checkpoint: str | Path) -> tuple[TrackTransformer, dict[str, Any]]:
    """A trained track transformer (eval mode) and its config.json, from `model.safetensors` only."""
    from anytraj.training.checkpoint import CONFIG_FILE, CheckpointError, config_entry

    model, meta = load_checkpoint(checkpoint, expected_type=MODEL_TYPE)
    where = Path(checkpoint) / CONFIG_FILE
    text = config_entry(meta, where, "text_encoder", dict)  # what every user reads besides the weights
    try:
        TextEncoderConfig(**text)
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"{where}: field 'text_encoder' does not fit TextEncoderConfig: {e}") from e
    views = config_entry(meta, where, "dataset.views", list)
    if not views or not all(isinstance(v, str) and v for v in views):
        raise CheckpointError(f"{where}: field 'dataset.views' must be a non-empty list of view names, got {views!r}")
    model.eval()
    return model, meta
