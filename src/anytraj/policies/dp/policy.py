"""Diffusion Policy (`dp`) and ATM Diffusion Policy (`atm_dp`) behind the policy interface.

Training: a sample is BC's / ATM's window of the last `frame_history` frames (images, proprio,
tracks of each frame from the frozen track transformer for ATM-DP) plus the chunk of the next
`pred_horizon` actions from the window's newest frame (past the episode end, the last action is
repeated, as Chi et al. pad). The loss is DDPM's: MSE of the predicted noise, at a uniformly drawn
diffusion step of diffusers' `DDPMScheduler`. An exponential moving average of the weights is kept
inside the model (`ema`, no gradients): its update runs at the start of every training forward,
from the weights of the optimizer steps so far, so it is saved and resumed with the checkpoint.

Acting: every frame is encoded once as it arrives (the encodings of the window are kept, as ATM
does); when the queue of actions is empty, `inference_steps` of diffusers' `DDIMScheduler` (eta 0)
denoise a chunk from seeded noise, and its first `action_steps` actions are executed one per step.
"""

from __future__ import annotations

import copy
from collections import deque
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812 (the PyTorch idiom)

from anytraj.data.policy_windows import PolicyWindowConfig, PolicyWindowDataset
from anytraj.policies.atm.policy import NUM_POINTS, frozen_track_predictions, load_run_track_transformer
from anytraj.policies.atm.track_cache import build_track_cache, predict_grid_tracks
from anytraj.policies.base import Policy, PolicyNeeds, TrainingData
from anytraj.policies.dp.configuration_dp import DiffusionPolicyConfig
from anytraj.policies.dp.modeling_dp import DiffusionPolicyNet, ema_decay, ema_update
from anytraj.training.bf16_inference import inference_autocast


class ChunkWindowDataset(PolicyWindowDataset):
    """`PolicyWindowDataset` items + "action_chunk" (H, A): the normalized actions t .. t+H-1 of the window's
    newest frame t, the last one repeated past the episode end."""

    def __init__(self, *args: Any, pred_horizon: int, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.pred_horizon = pred_horizon

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        item = super().__getitem__(index)
        demo, t = self.samples[index]
        actions = self.data[demo][0]  # (T, A) normalized
        steps = np.minimum(np.arange(t, t + self.pred_horizon), len(actions) - 1)
        item["action_chunk"] = torch.from_numpy(actions[steps])  # (H, A)
        return item


def _schedulers(config: DiffusionPolicyConfig) -> tuple[Any, Any]:
    """(DDPM for training, DDIM for inference) over the same noise schedule."""
    from diffusers import DDIMScheduler, DDPMScheduler

    common = {
        "num_train_timesteps": config.train_timesteps,
        "beta_schedule": config.beta_schedule,
        "clip_sample": True,
        "prediction_type": "epsilon",
    }
    ddim = DDIMScheduler(**common, set_alpha_to_one=True, steps_offset=0)
    ddim.set_timesteps(config.inference_steps)
    return DDPMScheduler(**common), ddim


class DiffusionPolicy(Policy):
    """Diffusion Policy, and with tracks (not bc_mode) ATM-DP: see the module docstring."""

    config_class = DiffusionPolicyConfig

    def __init__(self, config: DiffusionPolicyConfig) -> None:
        super().__init__()
        self.config = config
        self.net = DiffusionPolicyNet(config)
        # The averaged copy that acts (use_ema); never trained directly.
        self.ema = copy.deepcopy(self.net).requires_grad_(False) if config.use_ema else None
        self.register_buffer("ema_step", torch.zeros((), dtype=torch.long))  # EMA updates so far
        self.train_scheduler, self.sample_scheduler = _schedulers(config)
        self._history: deque = deque(maxlen=config.frame_history)
        self._queue: deque = deque()
        self._text: np.ndarray | None = None
        self._generator = torch.Generator()
        self.last_tracks: np.ndarray | None = None

    # -- declared needs and training ---------------------------------------------------------
    @classmethod
    def needs(cls, config: DiffusionPolicyConfig) -> PolicyNeeds:
        return PolicyNeeds(
            upstream=() if config.bc_mode else ("track_transformer",),
            frame_history=config.frame_history,
            text=config.bc_mode or config.resnet,
        )

    @classmethod
    def build_training(
        cls, make_config: Callable[..., DiffusionPolicyConfig], data: TrainingData, upstream: dict[str, Path]
    ) -> tuple[DiffusionPolicy, torch.utils.data.Dataset, dict[str, Any]]:
        probe = make_config()
        cache, horizon, tracks_extra = frozen_track_predictions(
            upstream,
            data,
            needed=not probe.bc_mode,
            missing="ATM-DP needs a trained track transformer (upstream 'track_transformer')",
        )
        config = make_config(num_points=NUM_POINTS, track_horizon=horizon)
        window_cfg = PolicyWindowConfig(frame_history=config.frame_history, seed=data.seed)
        train_set = ChunkWindowDataset(
            data.dataset,
            data.demos,
            data.views,
            cache,
            data.embeddings,
            data.action_norm,
            data.proprio_norm,
            window_cfg,
            proprio_keys=data.proprio_keys,
            pred_horizon=config.pred_horizon,
        )
        torch.manual_seed(data.seed)  # same seed, same initial weights (the caller restores the RNG)
        policy = cls(config)
        actions = torch.from_numpy(np.concatenate([train_set.data[d][0] for d in data.demos]))  # (N, A) normalized
        for net in (policy.net, policy.ema):
            if net is not None:
                net.set_action_range(actions.min(0).values, actions.max(0).values)
        return policy, train_set, {**tracks_extra, "window": asdict(window_cfg)}

    # -- training ----------------------------------------------------------------------------
    def _encode_window(self, net: DiffusionPolicyNet, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """A window batch -> the U-Net's condition (B, cond_dim)."""
        images = batch["images"]
        B, T = images.shape[:2]
        tracks = net.policy_tracks(batch)  # (B, T, V, K, L, 2), zeros in bc_mode
        text = batch.get("text_emb")  # (B, D_text)
        frame_text = text.repeat_interleave(T, dim=0) if self.config.bc_mode else None  # (B*T, D_text): ViT token
        frames = net.encode_frames(images.flatten(0, 1), tracks.flatten(0, 1), frame_text).view(B, T, -1)  # (B, T, De)
        proprio = batch["proprio"] if self.config.use_proprio else None
        return net.condition(frames, proprio, tracks[:, -1], text)

    def _check_batch(self, batch: dict[str, torch.Tensor], with_actions: bool) -> None:
        c = self.config
        self.net.check_batch(batch)  # images, proprio, tracks / text_emb
        if batch["images"].shape[1] != c.frame_history:
            raise ValueError(
                f"images has {batch['images'].shape[1]} frames, Diffusion Policy reads exactly "
                f"{c.frame_history} (the observation horizon)"
            )
        if with_actions:
            chunk = batch.get("action_chunk")
            want = (batch["images"].shape[0], c.pred_horizon, c.action_dim)
            if chunk is None or tuple(chunk.shape) != want:
                found = "none" if chunk is None else tuple(chunk.shape)
                raise ValueError(f"batch 'action_chunk' must be (B, pred_horizon, action_dim) = {want}, got {found}")

    def forward(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        """batch: a `ChunkWindowDataset` batch. Returns (DDPM noise-prediction MSE, metrics)."""
        self._check_batch(batch, with_actions=True)
        if self.ema is not None and self.training and torch.is_grad_enabled():
            # the average of the weights after every optimizer step so far (one step behind the live ones)
            ema_update(self.ema, self.net, ema_decay(int(self.ema_step), self.config))
            self.ema_step += 1
        cond = self._encode_window(self.net, batch)  # (B, G)
        x0 = self.net.to_unit(batch["action_chunk"].to(cond.dtype))  # (B, H, A) in [-1, 1]
        noise = torch.randn_like(x0)
        steps = torch.randint(0, self.config.train_timesteps, (x0.shape[0],), device=x0.device)
        noisy = self.train_scheduler.add_noise(x0, noise, steps)
        loss = F.mse_loss(self.net.denoise(noisy, steps, cond).float(), noise.float())
        return loss, {"loss": loss.item(), "noise_mse": loss.item()}

    # -- acting ------------------------------------------------------------------------------
    @property
    def acting_net(self) -> DiffusionPolicyNet:
        return self.ema if self.ema is not None else self.net

    @torch.no_grad()
    def sample_chunk(self, cond: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """(B, cond_dim) -> (B, H, A) normalized actions, by DDIM from Gaussian noise drawn with `generator`."""
        net, c = self.acting_net, self.config
        x = torch.randn(cond.shape[0], c.pred_horizon, c.action_dim, generator=generator).to(cond.dtype)
        for step in self.sample_scheduler.timesteps:
            eps = net.denoise(x, step.expand(x.shape[0]), cond)
            x = self.sample_scheduler.step(eps.float(), step, x.float()).prev_sample.to(cond.dtype)
        return net.from_unit(x.float())

    def setup_runtime(self, meta: dict[str, Any], path: Path) -> None:
        super().setup_runtime(meta, path)
        self.runtime["track_model"] = load_run_track_transformer(meta, Path(path), required=not self.config.bc_mode)

    @property
    def track_model(self) -> torch.nn.Module | None:
        return self.runtime.get("track_model")

    def reset(self, instruction: str) -> None:
        """Clear the frame history and the action queue; reseed the sampling noise."""
        self._history.clear()
        self._queue.clear()
        self._text = self.embed(instruction)
        self._generator.manual_seed(self.config.sample_seed)
        self.last_tracks = None

    def _frame_tracks(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        c = self.config
        if self.track_model is None:
            return np.zeros((len(self.views), c.num_points, c.track_horizon, 2), dtype=np.float32)
        frames = np.stack([obs[f"{v}_rgb"] for v in self.views])  # (V, H, W, 3)
        # the track transformer in its own measured precision unless one is set by hand or forced (as in ATM)
        tracks = predict_grid_tracks(
            self.track_model, frames, self._text, c.num_points, precision=self.precision_by_hand
        )
        return tracks  # (V, K, H_track, 2)

    @torch.no_grad()
    def select_action(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """Encode the newest frame; when the queue is empty, denoise a chunk and queue its first action_steps."""
        if self._text is None:
            raise RuntimeError("call policy.reset(instruction) at the start of every episode")
        self.check_views(obs)
        self.ensure_precision(obs)  # the first step: fp32 or bf16, whichever is faster here
        net = self.acting_net
        images = np.stack([obs[f"{v}_rgb"] for v in self.views]).astype(np.float32) / 255.0  # (V, H, W, 3)
        raw_tracks = self._frame_tracks(obs)
        self.last_tracks = raw_tracks
        was_training = self.training
        self.eval()
        try:
            with inference_autocast(self.precision, self, net):
                frame = {
                    "images": torch.from_numpy(images.transpose(0, 3, 1, 2))[None, None],  # (1, 1, V, 3, H, W)
                    "tracks": torch.from_numpy(raw_tracks)[None, None],  # (1, 1, V, K, H_track, 2)
                }
                tracks = net.policy_tracks(frame)[:, 0]  # (1, V, K, L, 2)
                text = torch.from_numpy(self._text)[None]  # (1, D_text)
                encoding = net.encode_frames(frame["images"][:, 0], tracks, text)  # (1, De)
                entry = (encoding, torch.from_numpy(self.proprio(obs))[None], tracks)
                while len(self._history) < self.config.frame_history - 1:  # episode start: repeat frame 0
                    self._history.append(entry)
                self._history.append(entry)
                if not self._queue:
                    frames, proprio, _ = (torch.stack(parts, dim=1) for parts in zip(*self._history, strict=True))
                    cond = net.condition(frames, proprio, tracks, text)  # (1, G)
                    chunk = self.sample_chunk(cond, self._generator)[0]  # (H, A)
                    self._queue.extend(chunk[: self.config.action_steps].numpy())
        finally:
            self.train(was_training)
        action = self.action_norm.unnormalize(self._queue.popleft())
        return np.clip(action, -1.0, 1.0)

    def action_chunk(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """(H, A): this step's action and the rest of its queued chunk (H <= action_steps); the queue is emptied,
        so the next call denoises a new chunk from the frames it has seen (one per chunk, for a client that
        executes the chunk open loop)."""
        first = self.select_action(obs)
        rest = [np.clip(self.action_norm.unnormalize(a), -1.0, 1.0) for a in self._queue]
        self._queue.clear()
        return np.stack([first, *rest]).astype(np.float32)

    def extras(self) -> dict[str, np.ndarray]:
        """{"tracks": (V, K, horizon, 2)} predicted for the newest frame (ATM-DP only)."""
        return {} if self.track_model is None or self.last_tracks is None else {"tracks": self.last_tracks}

    # -- offline diagnostics -----------------------------------------------------------------
    @torch.no_grad()
    def offline_errors(
        self, dataset: Path, demos: list[str], progress: bool = False, batch_size: int = 64
    ) -> tuple[dict[str, np.ndarray], list[str]]:
        """Batched over every frame's window (no augmentation): the first action of the chunk denoised there
        (what the closed loop would execute first) against the stored one, in normalized units."""
        from torch.utils.data import DataLoader
        from tqdm.auto import tqdm

        from anytraj.data.format import Dataset

        with Dataset(dataset) as ds:
            instructions = sorted({str(ds.attrs(d)["instruction"]) for d in demos})
            task_of = {d: str(ds.attrs(d)["task"]) for d in demos}
        embeddings = {text: self.embed(text) for text in instructions}
        cfg = self.config
        cache = None
        if self.track_model is not None:
            cache = build_track_cache(
                self.track_model, dataset, demos, self.views, embeddings, cfg.num_points, progress=progress
            )
        windows = PolicyWindowConfig(frame_history=cfg.frame_history, augment=False, color_jitter=False)
        data = ChunkWindowDataset(
            dataset,
            demos,
            self.views,
            cache,
            embeddings,
            self.action_norm,
            self.proprio_norm,
            windows,
            allow_action_free=True,
            proprio_keys=self.runtime["proprio_keys"],
            pred_horizon=cfg.pred_horizon,
        )
        generator = torch.Generator().manual_seed(cfg.sample_seed)
        was_training = self.training
        self.eval()
        errors = []
        try:
            for batch in tqdm(
                DataLoader(data, batch_size=batch_size, shuffle=False),
                desc="offline",
                unit="batch",
                disable=not progress,
            ):
                with inference_autocast(self.precision, self, self.acting_net):
                    chunk = self.sample_chunk(self._encode_window(self.acting_net, batch), generator)  # (B, H, A)
                errors.append((chunk[:, 0].float() - batch["action_chunk"][:, 0]).pow(2).mean(-1).numpy())
        finally:
            self.train(was_training)
        return {"mse": np.concatenate(errors)}, [task_of[d] for d, _ in data.samples]
