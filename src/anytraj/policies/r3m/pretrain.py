"""R3M's upstream stage: pre-train the image encoder on every training video, check it on held-out ones.

    result = train_r3m(dataset, train_cfg)                 # the R3M objective (modeling_r3m.py)
    check = time_contrastive_accuracy(result.last_path, dataset, held_out)

A video is one camera view of one training episode (labeled and action-free alike: R3M learns from
videos and their instructions, never from actions). In-domain: no Ego4D weights exist offline, so
the encoder starts from random weights and sees only this dataset's videos (the paper fine-tunes
Ego4D-pre-trained weights on its videos). The held-out check is the time-contrastive accuracy on
the `valid` episodes' videos: for random frame triplets s0 < s1 < s2, how often s1 is nearer to s0
than s2 is in the embedding (chance: 0.5), next to the same for the untrained encoder.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch

from anytraj.data.augment import random_shift
from anytraj.data.format import Dataset
from anytraj.data.splits import held_out_videos, training_videos
from anytraj.data.windows import H5WindowDataset
from anytraj.policies.r3m.configuration_r3m import R3MConfig, r3m_config_from_preset
from anytraj.policies.r3m.modeling_r3m import R3MModel, neg_distance
from anytraj.policies.upstream import StageBudget, UpstreamRun, chosen_checkpoint
from anytraj.text.encoder import TextEncoderConfig, embed_instructions
from anytraj.training.checkpoint import load_checkpoint, register_model
from anytraj.training.config import TrainConfig
from anytraj.training.loop import TrainResult, train
from anytraj.training.rng import preserved_global_state

MODEL_TYPE = "r3m_encoder"
register_model(MODEL_TYPE, R3MConfig, R3MModel)

# The most pre-training steps the benchmark gives R3M: measured here 1.2 s per step of 64 videos x 4 frames
# at 128 px (one thread, other jobs running), so ~14 min on mw10 (docs/methods/r3m.md).
MAX_STEPS = 700
# By the converge rule: an R3M epoch is one triplet per training video (mw10: ~14 steps of 64), so the held-out
# loss is measured every VALID_EVERY_EPOCHS epochs, up to MAX_EPOCHS (mw10: ~14,000 steps).
MAX_EPOCHS = 1000
VALID_EVERY_EPOCHS = 5


class R3MVideoDataset(H5WindowDataset):
    """One item per (episode, view) video: "frames" (4, 3, S, S) = [frame 0, s0, s1, s2] with s0 < s1 < s2
    drawn anew from (seed, epoch, index), each frame RandomShift-ed on its own; "text_emb" (D,)."""

    def __init__(
        self,
        dataset: Path,
        demos: list[str],
        views: list[str],
        embeddings: dict[str, np.ndarray],
        shift_pad: int = 4,
        seed: int = 0,
    ) -> None:
        super().__init__(dataset, seed)
        self.shift_pad = shift_pad
        with Dataset(dataset) as ds:
            info = {d: (ds.length(d), str(ds.attrs(d)["instruction"])) for d in demos}
        self.videos = [(d, v) for d in demos for v in views if info[d][0] >= 3]  # three distinct frames
        self.length = {d: n for d, (n, _) in info.items()}
        self.text = {d: np.asarray(embeddings[text], dtype=np.float32) for d, (_, text) in info.items()}

    def __len__(self) -> int:
        return len(self.videos)

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        demo, view = self.videos[index]
        rng = self.sample_rng(index)
        steps = [0, *np.sort(rng.choice(self.length[demo], size=3, replace=False)).tolist()]
        stored = self.file[f"data/{demo}/obs/{view}_rgb"]
        frames = [random_shift(stored[t].astype(np.float32) / 255.0, self.shift_pad, rng)[0] for t in steps]
        return {
            "frames": torch.from_numpy(np.ascontiguousarray(np.stack(frames).transpose(0, 3, 1, 2))),  # (4, 3, S, S)
            "text_emb": torch.from_numpy(self.text[demo]),
        }


def train_r3m(
    dataset: str | Path,
    train_cfg: TrainConfig,
    preset: str = "small",
    model_overrides: dict[str, Any] | None = None,
    text_cfg: TextEncoderConfig | None = None,
    resume: bool = False,
    validate: Callable[[Path], dict[str, float]] | None = None,
) -> TrainResult:
    """Pre-train the encoder on every training video of `dataset`; checkpoints in `train_cfg.out_dir` (last/, and
    best/ with `validate`: see `held_out_validation`)."""
    dataset = Path(dataset)
    text_cfg = text_cfg or TextEncoderConfig()
    with Dataset(dataset) as ds:
        demos, views = training_videos(ds), ds.views()
        instructions = sorted({str(ds.attrs(d)["instruction"]) for d in demos})
        image_size = ds.episode(demos[0], keys=[f"{views[0]}_rgb"]).obs[f"{views[0]}_rgb"].shape[1]
    out = Path(train_cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    embeddings = embed_instructions(instructions, text_cfg, cache_path=out / "text_cache.json")
    text_dim = len(next(iter(embeddings.values())))
    config = r3m_config_from_preset(preset, image_size=image_size, text_dim=text_dim, **(model_overrides or {}))
    train_set = R3MVideoDataset(dataset, demos, views, embeddings, seed=train_cfg.seed)
    with preserved_global_state():
        torch.manual_seed(train_cfg.seed)  # same seed, same initial weights
        model = R3MModel(config)
    extra = {
        "preset": preset,
        "dataset": {
            "path": str(dataset),
            "views": views,
            "image_size": image_size,
            "episodes": len(demos),
            "videos": len(train_set),
        },
        "text_encoder": asdict(text_cfg),
        "pretraining": "in-domain: random initialization, this dataset's training videos only (no Ego4D weights)",
    }
    return train(model, train_set, None, train_cfg, checkpoint_extra=extra, resume=resume, validate=validate)


def load_r3m(checkpoint: str | Path) -> tuple[R3MModel, dict[str, Any]]:
    model, meta = load_checkpoint(checkpoint, expected_type=MODEL_TYPE)
    model.eval()
    return model, meta


@torch.no_grad()
def time_contrastive_accuracy(
    model: R3MModel, dataset: str | Path, demos: list[str], views: list[str], triplets: int = 16, seed: int = 0
) -> dict[str, float] | None:
    """Over `triplets` random s0 < s1 < s2 per video (the same ones for any model, from `seed`): the fraction
    with s1 nearer to s0 than s2 in the embedding. None without videos."""
    was_training = model.training
    model.eval()
    hits = []
    try:
        with Dataset(dataset) as ds:
            for i, (demo, view) in enumerate((d, v) for d in demos for v in views):
                T = ds.length(demo)
                if T < 3:
                    continue
                rng = np.random.default_rng([seed, i])
                steps = np.stack([np.sort(rng.choice(T, size=3, replace=False)) for _ in range(triplets)])  # (n, 3)
                frames = ds.episode(demo, keys=[f"{view}_rgb"]).obs[f"{view}_rgb"][steps.reshape(-1)]  # (3n, S, S, 3)
                images = torch.from_numpy(frames).permute(0, 3, 1, 2).float().div_(255.0)
                z = model.embed(images).view(triplets, 3, -1)  # (n, 3, E)
                hits.append((neg_distance(z[:, 0], z[:, 1]) > neg_distance(z[:, 0], z[:, 2])).numpy())
    finally:
        model.train(was_training)
    if not hits:
        return None
    hits = np.concatenate(hits)
    return {"accuracy": float(hits.mean()), "triplets": int(hits.size)}


@torch.no_grad()
def held_out_loss(model: R3MModel, videos: R3MVideoDataset, batch_size: int = 64) -> float:
    """The R3M objective on held-out `videos` at epoch 0 of their seed (one fixed triplet and shift each), in
    fixed batches (the other videos of a batch are the negatives): the same number for the same weights."""
    was_training = model.training
    model.eval()
    total, count = 0.0, 0
    try:
        for batch in torch.utils.data.DataLoader(videos, batch_size=batch_size, shuffle=False):
            loss, _ = model(batch)
            total, count = total + float(loss) * len(batch["frames"]), count + len(batch["frames"])
    finally:
        model.train(was_training)
    return total / max(count, 1)


def held_out_validation(dataset: Path) -> Callable[[Path], dict[str, float]]:
    """A checkpoint -> {"loss": the R3M objective on the held-out videos, "accuracy": their time-contrastive
    accuracy}: the converge rule's validation of the pre-training."""
    with Dataset(dataset) as ds:
        held_out, views = held_out_videos(ds), ds.views()
        instructions = sorted({str(ds.attrs(d)["instruction"]) for d in held_out})
    if not held_out:
        raise ValueError(
            f"{dataset}: no held-out (valid) videos to validate R3M's pre-training on, which the "
            "converge budget rule needs"
        )
    videos: dict[str, R3MVideoDataset] = {}  # text encoder -> the held-out videos: embedded once per run

    def validate(checkpoint: Path) -> dict[str, float]:
        model, meta = load_r3m(checkpoint)
        key = json.dumps(meta["text_encoder"], sort_keys=True)
        if key not in videos:
            embeddings = embed_instructions(instructions, TextEncoderConfig(**meta["text_encoder"]))
            videos[key] = R3MVideoDataset(dataset, held_out, views, embeddings, seed=0)
        accuracy = time_contrastive_accuracy(model, dataset, held_out, views)
        return {"loss": held_out_loss(model, videos[key]), "accuracy": accuracy["accuracy"]}

    return validate


# -- the benchmark stage (registered in r3m/__init__.py) ---------------------------------------------------


def stage_config(budget: StageBudget) -> dict[str, Any]:
    """The track transformer's pre-training budget: its steps (capped at MAX_STEPS, which is also the length
    when it trains by epochs: one R3M epoch is one triplet per video, a few steps), batch, lr and warm-up.
    fp32, fixed: a stage trained once and shared across machines should not change precision with the CPU
    (here, without native bf16, convolutions in bf16 autocast ran ~5x slower than in fp32)."""
    rule = budget.converge
    steps = min(budget.pretrain_steps or MAX_STEPS, MAX_STEPS)
    length = {"max_steps": steps} if rule is None else rule.train_fields(MAX_EPOCHS, VALID_EVERY_EPOCHS)
    train_cfg = TrainConfig(
        out_dir="",
        **length,
        batch_size=budget.pretrain_batch_size,
        lr=budget.pretrain_lr,
        warmup_epochs=budget.pretrain_warmup_epochs,
        precision="fp32",
        seed=0,
    )
    config = {
        "preset": "small",
        "model": r3m_config_from_preset("small").to_dict(),
        "train": {k: v for k, v in train_cfg.to_dict().items() if k not in ("out_dir", "progress")},
    }
    if rule is not None:
        config["validation"] = "the R3M objective on the valid split's videos, one fixed triplet each"
    return config


def stage_checkpoint(run_dir: Path) -> Path:
    return chosen_checkpoint(run_dir)


def run_stage(run: UpstreamRun) -> dict[str, Any]:
    """Pre-train, then the held-out time-contrastive accuracy, trained and untrained (seed 0)."""
    train_cfg = TrainConfig.from_dict({**run.config["train"], "out_dir": str(run.run_dir), "progress": run.progress})
    resume = run.resume and (run.run_dir / "resume" / "training_state.pt").exists()
    validate = None if train_cfg.early_stop_patience is None else held_out_validation(run.dataset)
    result = train_r3m(run.dataset, train_cfg, run.config["preset"], resume=resume, validate=validate)
    model, meta = load_r3m(chosen_checkpoint(run.run_dir))
    with Dataset(run.dataset) as ds:
        held_out = held_out_videos(ds)
    trained = time_contrastive_accuracy(model, run.dataset, held_out, meta["dataset"]["views"])
    metrics: dict[str, Any] = {"training videos": meta["dataset"]["videos"], "steps": result.step}
    if validate is not None:
        metrics |= {"epochs": result.epochs, "stopped early": result.stopped_early}
    if trained is None:
        return {"metrics": metrics, "note": "No held-out videos: the representation check did not run."}
    with preserved_global_state():
        torch.manual_seed(train_cfg.seed)
        untrained = time_contrastive_accuracy(R3MModel(model.config), run.dataset, held_out, meta["dataset"]["views"])
    metrics |= {
        "held-out time-contrastive accuracy": trained["accuracy"],
        "held-out time-contrastive accuracy, untrained encoder": untrained["accuracy"],
        "held-out triplets": trained["triplets"],
    }
    note = (
        "In-domain pre-training (no Ego4D weights offline). Accuracy: how often, for frames s0 < s1 < s2 of a "
        "held-out video, s1 is nearer to s0 than s2 in the embedding (chance 0.5)."
    )
    return {"metrics": metrics, "note": note, "details": {"trained": trained, "untrained": untrained}}
