"""UniPi's upstream stages: train the video diffusion model on every training video, check it on held-out ones.

    result = train_video_model(dataset, train_cfg, kind="plan")   # modeling_unipi.VideoDiffusionModel
    export_video_model(result.last_path, run_dir / "video_model") # the EMA weights: what policies sample with
    check = generation_check(model, dataset, held_out)            # generated vs true frames, vs copying

A training video is one training episode's third-person view (labeled and action-free alike, never a
`valid` one; data/splits.py); a clip is a condition frame drawn uniformly (AVDC) and the frames the
model predicts from it: `plan` 7 frames spaced evenly to the episode's end, `replan` the frame 8 steps
ahead. The held-out check asks the EMA model for every held-out video's plan from frame 0 (`plan`) or
for the frame 8 ahead of frames 0, 8, 16, ... (`replan`), and measures the MSE (pixels in [0, 1], at the
model's resolution) against the true frames next to the MSE of copying the condition frame; it saves a
PNG strip and an mp4 of generated next to real frames inside the exported checkpoint folder
(`held_out_plans.png`, `held_out_plans.mp4`), so a results folder that stores the checkpoint stores them.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch

from anytraj.atomic import atomic_file
from anytraj.data.format import Dataset
from anytraj.data.splits import held_out_videos, training_videos
from anytraj.data.windows import H5WindowDataset
from anytraj.policies.unipi.configuration_unipi import VideoModelConfig, video_model_config
from anytraj.policies.unipi.modeling_unipi import VideoDiffusionModel, frames_to_unit, resize_frames
from anytraj.policies.upstream import StageBudget, UpstreamRun, chosen_checkpoint
from anytraj.text.encoder import TextEncoderConfig, embed_instructions
from anytraj.training.checkpoint import load_checkpoint, register_model, save_checkpoint
from anytraj.training.config import TrainConfig
from anytraj.training.loop import TrainResult, train
from anytraj.training.rng import preserved_global_state

MODEL_TYPE = "unipi_video_model"
register_model(MODEL_TYPE, VideoModelConfig, VideoDiffusionModel)

# Upstream kinds: UniPi's plan model and UniPi-Replan's fixed-horizon model.
PLAN_KIND, REPLAN_KIND = "video_model", "video_model_replan"
KIND_OF_STAGE = {PLAN_KIND: "plan", REPLAN_KIND: "replan"}
EXPORT_DIR = "video_model"
STRIP_PNG, STRIP_MP4 = "held_out_plans.png", "held_out_plans.mp4"

# The most training steps the benchmark gives each video model (see `stage_config`).
MAX_STEPS = 1000
# By the converge rule: an epoch is one clip per training video (mw10: ~17 steps of 32), so the held-out loss is
# measured every VALID_EVERY_EPOCHS epochs, up to MAX_EPOCHS.
MAX_EPOCHS = 1000
VALID_EVERY_EPOCHS = 5
# At most this many training samples per step (the track transformer's batch otherwise).
MAX_BATCH = 32
# The video model preset of the benchmark's stages (at every benchmark scale: the scale sets the budget).
STAGE_PRESET = "small"


def clip_indices(length: int, start: int, num_frames: int, stride: int | None) -> np.ndarray:
    """The frame indices (num_frames,) a clip starting at `start` predicts: spaced evenly to the episode's last
    frame (stride None: start + floor(k * (length - 1 - start) / num_frames), k = 1..N, the last one exactly
    the last frame), or every `stride` frames, clamped to the last frame."""
    if stride is None:
        left = length - 1 - start
        return start + (np.arange(1, num_frames + 1) * left) // num_frames
    return np.minimum(start + stride * np.arange(1, num_frames + 1), length - 1)


def load_video(file, demo: str, view: str, size: int) -> torch.Tensor:
    """One episode's view at the model's resolution: (T, 3, size, size) uint8, area-resized from the stored frames
    and rounded back to uint8 (what every consumer caches: 3 KB per frame at 32 px instead of 48 KB at 128 px)."""
    stored = file[f"data/{demo}/obs/{view}_rgb"]
    chunks = [resize_frames(frames_to_unit(stored[i : i + 64]), size) for i in range(0, len(stored), 64)]
    return torch.cat(chunks).mul_(255).round_().to(torch.uint8)


def unit(frames: torch.Tensor) -> torch.Tensor:
    """uint8 frames from `load_video` -> float in [0, 1]."""
    return frames.float().div_(255.0)


class VideoClipDataset(H5WindowDataset):
    """One item per training video: "cond" (3, s, s) the condition frame, "frames" (N, 3, s, s) what the model
    predicts from it, "text_emb" (D,); the start frame drawn anew from (seed, epoch, index). Each video is read
    and resized once (`load_video`) and kept: mw10's 550 training videos take ~135 MB at 32 px."""

    def __init__(
        self,
        dataset: Path,
        demos: list[str],
        config: VideoModelConfig,
        embeddings: dict[str, np.ndarray],
        seed: int = 0,
    ) -> None:
        super().__init__(dataset, seed)
        self.config = config
        with Dataset(dataset) as ds:
            info = {d: (ds.length(d), str(ds.attrs(d)["instruction"])) for d in demos}
        self.demos = [d for d in demos if info[d][0] >= 2]  # a condition frame and at least one after it
        self.length = {d: info[d][0] for d in self.demos}
        self.text = {d: np.asarray(embeddings[info[d][1]], dtype=np.float32) for d in self.demos}
        self._videos: dict[str, torch.Tensor] = {}

    def __len__(self) -> int:
        return len(self.demos)

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        c, demo = self.config, self.demos[index]
        T = self.length[demo]
        rng = self.sample_rng(index)
        start = int(rng.integers(T - 1)) if c.random_start else 0  # never the last frame: something to predict
        steps = np.concatenate([[start], clip_indices(T, start, c.num_frames, c.frame_stride)])
        if demo not in self._videos:
            self._videos[demo] = load_video(self.file, demo, c.view, c.image_size)
        frames = unit(self._videos[demo][torch.from_numpy(steps)])  # (1 + N, 3, s, s)
        return {"cond": frames[0], "frames": frames[1:], "text_emb": torch.from_numpy(self.text[demo])}

    def __getstate__(self) -> dict:
        return {**super().__getstate__(), "_videos": {}}  # each worker reads the videos it is asked for


def _check_view(ds: Dataset, view: str) -> None:
    if view not in ds.views():
        raise ValueError(f"{ds.path}: the video model models view {view!r}, the dataset has {ds.views()}")


def train_video_model(
    dataset: str | Path,
    train_cfg: TrainConfig,
    kind: str = "plan",
    preset: str = "small",
    model_overrides: dict[str, Any] | None = None,
    text_cfg: TextEncoderConfig | None = None,
    resume: bool = False,
    validate: Callable[[Path], dict[str, float]] | None = None,
) -> TrainResult:
    """Train the `kind` ("plan" | "replan") video model on every training video of `dataset` (last/ in out_dir, and
    best/ with `validate`: see `held_out_validation`)."""
    dataset = Path(dataset)
    text_cfg = text_cfg or TextEncoderConfig()
    probe = video_model_config(preset, kind, **(model_overrides or {}))
    with Dataset(dataset) as ds:
        _check_view(ds, probe.view)
        demos = training_videos(ds)
        instructions = sorted({str(ds.attrs(d)["instruction"]) for d in demos})
        source_size = ds.episode(demos[0], keys=[f"{probe.view}_rgb"]).obs[f"{probe.view}_rgb"].shape[1]
    out = Path(train_cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    embeddings = embed_instructions(instructions, text_cfg, cache_path=out / "text_cache.json")
    text_dim = len(next(iter(embeddings.values())))
    config = video_model_config(preset, kind, text_dim=text_dim, **(model_overrides or {}))
    train_set = VideoClipDataset(dataset, demos, config, embeddings, seed=train_cfg.seed)
    with preserved_global_state():
        torch.manual_seed(train_cfg.seed)  # same seed, same initial weights
        model = VideoDiffusionModel(config)
    extra = {
        "preset": preset,
        "kind": kind,
        "dataset": {
            "path": str(dataset),
            "view": config.view,
            "source_image_size": source_size,
            "episodes": len(demos),
            "videos": len(train_set),
        },
        "text_encoder": asdict(text_cfg),
        "pretraining": "in-domain: random initialization, this dataset's training videos only",
    }
    return train(model, train_set, None, train_cfg, checkpoint_extra=extra, resume=resume, validate=validate)


@torch.no_grad()
def held_out_loss(model: VideoDiffusionModel, clips: VideoClipDataset, batch_size: int = 32, seed: int = 0) -> dict:
    """The training loss of the averaged (EMA) weights on held-out clips, at noise, diffusion steps and instruction
    drops drawn from `seed`: the same numbers for the same weights. {"loss" (min-SNR weighted), "v_mse"}."""
    sampler = model.sampler()
    generator = torch.Generator().manual_seed(seed)
    sums, count = {"loss": 0.0, "v_mse": 0.0}, 0
    for batch in torch.utils.data.DataLoader(clips, batch_size=batch_size, shuffle=False):
        terms = sampler.loss_terms(batch, generator)
        n = len(batch["cond"])
        sums = {k: v + float(terms[k]) * n for k, v in sums.items()}
        count += n
    return {k: v / max(count, 1) for k, v in sums.items()}


def held_out_validation(dataset: Path) -> Callable[[Path], dict[str, float]]:
    """A training checkpoint -> `held_out_loss` on one fixed clip of every held-out video: the converge rule's
    validation of a video model (its denoising loss, not a generation: 1/100 of a sampled plan's cost)."""
    with Dataset(dataset) as ds:
        held_out = held_out_videos(ds)
        instructions = sorted({str(ds.attrs(d)["instruction"]) for d in held_out})
    if not held_out:
        raise ValueError(
            f"{dataset}: no held-out (valid) videos to validate the video model on, which the converge "
            "budget rule needs"
        )

    clips: dict[str, VideoClipDataset] = {}  # (text encoder, model shape) -> the held-out clips: made once per run

    def validate(checkpoint: Path) -> dict[str, float]:
        model, meta = load_checkpoint(checkpoint, expected_type=MODEL_TYPE)
        key = json.dumps([meta["text_encoder"], model.config.to_dict()], sort_keys=True)
        if key not in clips:
            embeddings = embed_instructions(instructions, TextEncoderConfig(**meta["text_encoder"]))
            clips[key] = VideoClipDataset(dataset, held_out, model.config, embeddings, seed=0)  # epoch 0: fixed
        return held_out_loss(model, clips[key])

    return validate


def export_video_model(trained: str | Path, target: str | Path) -> Path:
    """Save the averaged (EMA) weights of the trained model at `trained` as a model without an EMA copy at
    `target`: the checkpoint policies sample with (half the size of the training checkpoint)."""
    model, meta = load_checkpoint(trained, expected_type=MODEL_TYPE)
    keep = {k: v for k, v in meta.items() if k not in ("model_type", "model_config", "anytraj_version")}
    step = int(model.ema_step)
    note = f"the EMA of the weights after {step} optimizer steps" if model.ema is not None else "the trained weights"
    return save_checkpoint(target, model.sampler(), {**keep, "weights": note, "trained_checkpoint": str(trained)})


def load_video_model(checkpoint: str | Path) -> tuple[VideoDiffusionModel, dict[str, Any]]:
    model, meta = load_checkpoint(checkpoint, expected_type=MODEL_TYPE)
    return model.eval(), meta


# -- the held-out check ----------------------------------------------------------------------------------


class Clip(NamedTuple):
    """One checked generation: the condition frame (3, s, s) at `start`, the generated and true frames (N, 3, s, s)."""

    demo: str
    task: str
    start: int
    cond: torch.Tensor
    generated: torch.Tensor | None
    true: torch.Tensor


@torch.no_grad()
def generation_check(
    model: VideoDiffusionModel,
    dataset: str | Path,
    demos: list[str],
    embeddings: dict[str, np.ndarray],
    seed: int = 0,
    batch_size: int = 16,
    sample_steps: int | None = None,
) -> dict[str, Any] | None:
    """Generated (`sample_steps` DDIM steps, default the model's) against true frames of `demos`: per clip
    (plan: from frame 0; replan: from frames 0, H, 2H, ... before the last), the MSE per predicted frame, and
    the same for copying the condition frame. None without clips. Also returns the arrays of the clips for the
    strips ("arrays": [Clip])."""
    import h5py

    c = model.config
    clips: list[Clip] = []
    with Dataset(dataset) as ds:
        _check_view(ds, c.view)
        meta = {d: (ds.length(d), str(ds.attrs(d)["instruction"]), str(ds.attrs(d)["task"])) for d in demos}
    with h5py.File(dataset, "r") as f:
        for demo in demos:
            T, _, task = meta[demo]
            if T < 2:
                continue
            starts = [0] if c.frame_stride is None else list(range(0, T - 1, c.frame_stride))
            video = load_video(f, demo, c.view, c.image_size)  # (T, 3, s, s) uint8
            for start in starts:
                steps = np.concatenate([[start], clip_indices(T, start, c.num_frames, c.frame_stride)])
                frames = unit(video[torch.from_numpy(steps)])
                clips.append(Clip(demo, task, start, frames[0], None, frames[1:]))
    if not clips:
        return None
    generator = torch.Generator().manual_seed(seed)
    generated = []
    for i in range(0, len(clips), batch_size):
        part = clips[i : i + batch_size]
        cond = torch.stack([clip.cond for clip in part])  # (b, 3, s, s)
        text = torch.from_numpy(np.stack([embeddings[meta[clip.demo][1]] for clip in part])).float()
        generated.append(model.sample(cond, text, steps=sample_steps, generator=generator))  # (b, N, 3, s, s)
    generated = torch.cat(generated)
    true = torch.stack([clip.true for clip in clips])  # (n, N, 3, s, s)
    cond = torch.stack([clip.cond for clip in clips])  # (n, 3, s, s)
    gen_mse = (generated - true).pow(2).mean(dim=(2, 3, 4))  # (n, N)
    copy_mse = (cond[:, None] - true).pow(2).mean(dim=(2, 3, 4))  # (n, N)
    # where the scene moves (a true pixel differs from the condition frame's): what copying cannot fake
    moving = ((true - cond[:, None]).abs().amax(dim=2, keepdim=True) > MOTION_THRESHOLD).float()  # (n, N, 1, s, s)
    channels_moving = moving.sum() * 3

    def on_moving(pred: torch.Tensor) -> float | None:
        return float(((pred - true).pow(2) * moving).sum() / channels_moving) if channels_moving > 0 else None

    return {
        "clips": len(clips),
        "videos": len({clip.demo for clip in clips}),
        "generated_mse": float(gen_mse.mean()),
        "copy_mse": float(copy_mse.mean()),
        "generated_mse_moving": on_moving(generated),
        "copy_mse_moving": on_moving(cond[:, None].expand_as(true)),
        "moving_fraction": float(moving.mean()),
        "generated_mse_per_frame": gen_mse.mean(0).tolist(),
        "copy_mse_per_frame": copy_mse.mean(0).tolist(),
        "arrays": [clip._replace(generated=generated[i]) for i, clip in enumerate(clips)],
    }


SAMPLE_STEP_CANDIDATES = (1, 2, 3, 5, 10, 20)
# A pixel "moves" when a channel of the true frame differs from the condition frame's by more than this ([0, 1]).
MOTION_THRESHOLD = 0.05


def choose_sample_steps(
    model: VideoDiffusionModel,
    dataset: str | Path,
    embeddings: dict[str, np.ndarray],
    candidates: tuple[int, ...] = SAMPLE_STEP_CANDIDATES,
    max_videos: int = 16,
) -> tuple[int, dict[int, float]]:
    """The DDIM step count whose generations are closest to the true frames (MSE) on held-out videos
    (up to `max_videos`, spread over the `valid` split; never a training or evaluation episode), and
    the MSE of every candidate. A small video model trained briefly can be a good one-step denoiser
    and still drift over a long DDIM chain (mw10's plan model: 0.0062 at 2 steps, 0.0139 at 10, 0.0174
    at 50), so the count is measured, not assumed. Without held-out videos: the model's own count."""
    with Dataset(dataset) as ds:
        held_out = held_out_videos(ds)
        held_out = held_out[:: max(1, len(held_out) // max_videos)][:max_videos]
        held_out = [d for d in held_out if str(ds.attrs(d)["instruction"]) in embeddings]  # the caller embedded
    errors: dict[int, float] = {}
    for steps in (n for n in candidates if n <= model.config.train_timesteps):
        check = generation_check(model, dataset, held_out, embeddings, sample_steps=steps)
        if check is None:  # no held-out video, or all too short
            return model.config.sample_steps, {}
        errors[steps] = check["generated_mse"]
    return min(errors, key=errors.__getitem__), errors


def _to_uint8(x: torch.Tensor, scale: int) -> np.ndarray:
    """(3, s, s) in [0, 1] -> (s * scale, s * scale, 3) uint8, nearest-neighbour upscaled."""
    image = (x.clamp(0, 1) * 255).round().to(torch.uint8).permute(1, 2, 0).numpy()
    return image.repeat(scale, axis=0).repeat(scale, axis=1)


def _pick_clips(arrays: list[Clip], rows: int, replan: bool) -> list[Clip]:
    """plan: up to `rows` clips, the first held-out video of each task first; replan: every clip of the first
    held-out video of each of up to `rows` tasks (its episode, H steps at a time)."""
    if not replan:
        first, rest, tasks = [], [], set()
        for clip in arrays:
            (rest if clip.task in tasks else first).append(clip)
            tasks.add(clip.task)
        return (first + rest)[:rows]
    video_of_task: dict[str, str] = {}
    for clip in arrays:
        video_of_task.setdefault(clip.task, clip.demo)
    chosen = set(list(video_of_task.values())[:rows])
    return [clip for clip in arrays if clip.demo in chosen]


def write_strips(check: dict[str, Any], folder: Path, replan: bool, rows: int = 10, scale: int = 2) -> list[Path]:
    """The generated frames next to the real ones: a PNG strip and an mp4 in `folder` (see the module docstring).

    plan: per held-out video (one per task first), a row [condition, generated 1..N] above [condition, real 1..N];
    the video plays the plans frame by frame, generated left, real right. replan: per task, one video's clips
    [frame t | predicted t + H | real t + H] side by side, one video frame per clip."""
    import imageio.v2 as imageio
    from PIL import Image

    gap = 2
    picked = _pick_clips(check["arrays"], rows, replan)
    if not picked:
        return []
    if not replan:
        strip_rows = []
        for clip in picked:
            for frames in (clip.generated, clip.true):
                tiles = [_to_uint8(clip.cond, scale)] + [_to_uint8(f, scale) for f in frames]
                strip_rows.append(np.concatenate([np.pad(t, ((0, gap), (0, gap), (0, 0))) for t in tiles], axis=1))
        strip = np.concatenate(strip_rows, axis=0)
        video = []
        N = picked[0].true.shape[0]
        for k in range(N + 1):  # frame 0 = the condition frame in both columns
            row_images = []
            for clip in picked:
                left = clip.cond if k == 0 else clip.generated[k - 1]
                right = clip.cond if k == 0 else clip.true[k - 1]
                row_images.append(np.concatenate([_to_uint8(left, 2 * scale), _to_uint8(right, 2 * scale)], axis=1))
            video.append(np.concatenate(row_images, axis=0))
    else:
        by_video: dict[str, list[Clip]] = {}
        for clip in picked:
            by_video.setdefault(clip.demo, []).append(clip)
        strip_rows = []
        for clips in by_video.values():  # one row per video: its clips, each [t | predicted | real] stacked
            tiles = [
                np.concatenate(
                    [_to_uint8(c.cond, scale), _to_uint8(c.generated[0], scale), _to_uint8(c.true[0], scale)], axis=0
                )
                for c in clips[:10]
            ]
            strip_rows.append(np.concatenate([np.pad(t, ((0, gap), (0, gap), (0, 0))) for t in tiles], axis=1))
        width = max(r.shape[1] for r in strip_rows)
        strip = np.concatenate([np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0))) for r in strip_rows], axis=0)
        longest = max(len(clips) for clips in by_video.values())
        video = []
        for k in range(longest):
            row_images = []
            for clips in by_video.values():
                c = clips[min(k, len(clips) - 1)]
                row_images.append(
                    np.concatenate(
                        [
                            _to_uint8(c.cond, 2 * scale),
                            _to_uint8(c.generated[0], 2 * scale),
                            _to_uint8(c.true[0], 2 * scale),
                        ],
                        axis=1,
                    )
                )
            video.append(np.concatenate(row_images, axis=0))
    folder.mkdir(parents=True, exist_ok=True)
    png = folder / STRIP_PNG
    Image.fromarray(strip).save(png)
    mp4 = folder / STRIP_MP4
    with (
        atomic_file(mp4, keep_suffix=True) as tmp,
        imageio.get_writer(
            tmp, format="FFMPEG", mode="I", fps=2, codec="libx264", pixelformat="yuv420p", quality=7, macro_block_size=2
        ) as writer,
    ):
        for frame in video:
            writer.append_data(np.pad(frame, ((0, frame.shape[0] % 2), (0, frame.shape[1] % 2), (0, 0)), mode="edge"))
    return [png, mp4]


# -- the benchmark stages (registered in unipi/__init__.py) ------------------------------------------------


def stage_config(kind: str, budget: StageBudget) -> dict[str, Any]:
    """The track transformer's pre-training budget: its steps capped at MAX_STEPS (also the length when it trains
    by epochs: one video-model epoch is one clip per video, a few steps), its batch capped at MAX_BATCH, its lr;
    warm-up 5 % of the steps, gradient clip 1 (AVDC), fp32 (no native bf16 here: convolutions in bf16 autocast
    are emulated and slower)."""
    rule = budget.converge
    steps = min(budget.pretrain_steps or MAX_STEPS, MAX_STEPS)
    length = {"max_steps": steps} if rule is None else rule.train_fields(MAX_EPOCHS, VALID_EVERY_EPOCHS)
    train_cfg = TrainConfig(
        out_dir="",
        **length,
        batch_size=min(budget.pretrain_batch_size, MAX_BATCH),
        lr=budget.pretrain_lr,
        warmup_steps=max(1, steps // 20),
        grad_clip=1.0,
        weight_decay=0.0,
        precision="fp32",
        seed=0,
    )
    model = video_model_config(STAGE_PRESET, KIND_OF_STAGE[kind])
    config = {
        "preset": STAGE_PRESET,
        "kind": KIND_OF_STAGE[kind],
        "model": model.to_dict(),
        "train": {k: v for k, v in train_cfg.to_dict().items() if k not in ("out_dir", "progress")},
    }
    if rule is not None:
        config["validation"] = "the EMA weights' denoising loss on one fixed clip of each valid-split video"
    return config


def stage_checkpoint(run_dir: Path) -> Path:
    return run_dir / EXPORT_DIR


def run_stage(run: UpstreamRun) -> dict[str, Any]:
    """Train, export the EMA weights, then the held-out generation check and its strips (seed 0)."""
    kind = run.config["kind"]
    train_cfg = TrainConfig.from_dict({**run.config["train"], "out_dir": str(run.run_dir), "progress": run.progress})
    resume = run.resume and (run.run_dir / "resume" / "training_state.pt").exists()
    validate = None if train_cfg.early_stop_patience is None else held_out_validation(run.dataset)
    result = train_video_model(run.dataset, train_cfg, kind, run.config["preset"], resume=resume, validate=validate)
    target = export_video_model(chosen_checkpoint(run.run_dir), stage_checkpoint(run.run_dir))
    model, meta = load_video_model(target)
    c = model.config
    metrics: dict[str, Any] = {
        "training videos": meta["dataset"]["videos"],
        "steps": result.step,
        "resolution (px)": c.image_size,
        "parameters": model.num_parameters(),
        "DDIM steps": c.sample_steps,
    }
    if validate is not None:
        metrics |= {"epochs": result.epochs, "stopped early": result.stopped_early}
    what = (
        "7 frames spaced evenly to the episode end, from frame 0"
        if kind == "plan"
        else f"the frame {c.frame_stride} steps ahead, from frames 0, {c.frame_stride}, ..."
    )
    with Dataset(run.dataset) as ds:
        held_out = held_out_videos(ds)
        instructions = sorted({str(ds.attrs(d)["instruction"]) for d in held_out})
    if not held_out:
        return {"metrics": metrics, "note": f"Predicts {what}. No held-out videos: the generation check did not run."}
    embeddings = embed_instructions(instructions, TextEncoderConfig(**meta["text_encoder"]))
    check = generation_check(model, run.dataset, held_out, embeddings)
    if check is None:
        return {"metrics": metrics, "note": f"Predicts {what}. The held-out videos are too short to check."}
    strips = write_strips(check, target, replan=kind == "replan")
    metrics |= {
        "held-out generation MSE": check["generated_mse"],
        "held-out MSE, copying the condition frame": check["copy_mse"],
        "held-out generation MSE, last frame": check["generated_mse_per_frame"][-1],
        "held-out MSE, copying, last frame": check["copy_mse_per_frame"][-1],
        "held-out generation MSE, moving pixels": check["generated_mse_moving"],
        "held-out MSE, copying, moving pixels": check["copy_mse_moving"],
        "held-out share of moving pixels": check["moving_fraction"],
        "held-out clips": check["clips"],
    }
    # The results folder keeps the checkpoint under upstream/<stage>/checkpoint/ (the stage runs in out/<stage>/),
    # beside the report: links relative to the report.
    stored = f"upstream/{run.run_dir.name}/checkpoint"
    note = (
        f"In-domain video diffusion at {c.image_size} px, predicting {what}. MSE of pixels in [0, 1] against the "
        f"true frames (EMA weights, DDIM {c.sample_steps} steps, guidance {c.guidance_scale}), next to copying "
        f"the condition frame. Generated next to real frames: [{STRIP_PNG}]({stored}/{STRIP_PNG}), "
        f"[{STRIP_MP4}]({stored}/{STRIP_MP4})."
    )
    details = {k: v for k, v in check.items() if k != "arrays"} | {"strips": [p.name for p in strips]}
    return {"metrics": metrics, "note": note, "details": details}
