"""UniPi's two networks: the language-conditioned video diffusion model and the goal-conditioned policy.

B = batch, N = predicted frames, s = the video model's frame side, D = instruction width,
E = the UNet's timestep-embedding width (4 x its first level), V = observed views, S = the policy's
image side, T = frames of the policy's window, A = action width.

    VideoDiffusionModel (AVDC's recipe on diffusers' UNet2DModel)
      input      [condition frame, N noisy frames] stacked along channels, in [-1, 1]   (B, 3 + 3N, s, s)
      step       UNet2DModel's sinusoidal timestep embedding -> MLP                     (B, E)
      text       MLP(instruction embedding, or the learned null embedding 10 % of the time) (B, E),
                 added to the step embedding (class_embed_type="identity")
      output     v-prediction of the N frames                                          (B, 3N, s, s)
      loss       min-SNR-weighted MSE against v = sqrt(abar) * eps - sqrt(1 - abar) * x0 at a uniform step
      sampling   DDIM (eta 0) from Gaussian noise; classifier-free guidance when guidance_scale != 1

    GoalConditionedNet (BC's `TrackPolicy`, no tracks, no text, V + 1 views, A + 1 outputs)
      images (B, T, V, 3, S, S) + the goal (B, 3, s, s) upsampled to S as view V + 1
      -> spatial encoder per frame -> causal temporal decoder -> (B, T, A + 1) = [action, done]
"""

from __future__ import annotations

import copy

import torch
import torch.nn.functional as F  # noqa: N812 (the PyTorch idiom)
from torch import nn

from anytraj.policies.common.modeling_track_policy import TrackPolicy
from anytraj.policies.unipi.configuration_unipi import UniPiPolicyConfig, VideoModelConfig


def resize_frames(frames: torch.Tensor, size: int) -> torch.Tensor:
    """(..., 3, H, W) float -> (..., 3, size, size) by area averaging (exact block means when H is a multiple)."""
    if frames.shape[-1] == size and frames.shape[-2] == size:
        return frames
    lead = frames.shape[:-3]
    out = F.interpolate(frames.reshape(-1, *frames.shape[-3:]).float(), size=(size, size), mode="area")
    return out.reshape(*lead, 3, size, size)


def frames_to_unit(frames) -> torch.Tensor:
    """(..., H, W, 3) uint8 frames (numpy or torch) -> (..., 3, H, W) float in [0, 1]."""
    x = torch.as_tensor(frames)
    return x.movedim(-1, -3).float().div_(255.0)


def ema_decay(step: int, config: VideoModelConfig) -> float:
    """diffusers' EMAModel decay (with warm-up) after `step` updates: 1 - (1 + step / inv_gamma)^-power, in [0, max]."""
    if step <= 0:
        return 0.0
    decay = 1 - (1 + step / config.ema_inv_gamma) ** -config.ema_power
    return min(max(decay, 0.0), config.ema_max_decay)


def schedulers(config: VideoModelConfig):
    """(DDPM for training, DDIM for sampling) over the same cosine schedule, v-prediction."""
    from diffusers import DDIMScheduler, DDPMScheduler

    common = {
        "num_train_timesteps": config.train_timesteps,
        "beta_schedule": config.beta_schedule,
        "prediction_type": "v_prediction",
        "clip_sample": True,
    }
    ddim = DDIMScheduler(**common, set_alpha_to_one=True, steps_offset=0, timestep_spacing="trailing")
    return DDPMScheduler(**common), ddim


class Denoiser(nn.Module):
    """UNet2DModel + the instruction MLP: (B, 3 + 3N, s, s), (B,) steps, (B, D) text -> (B, 3N, s, s)."""

    def __init__(self, config: VideoModelConfig) -> None:
        super().__init__()
        from diffusers import UNet2DModel

        c = config
        levels = len(c.channel_mult)
        down, up = ["DownBlock2D"] * levels, ["UpBlock2D"] * levels
        if c.attention:
            down[-1], up[0] = "AttnDownBlock2D", "AttnUpBlock2D"
        self.unet = UNet2DModel(
            sample_size=c.image_size,
            in_channels=3 + 3 * c.num_frames,
            out_channels=3 * c.num_frames,
            block_out_channels=c.block_out_channels,
            down_block_types=tuple(down),
            up_block_types=tuple(up),
            layers_per_block=c.layers_per_block,
            norm_num_groups=c.norm_groups,
            attention_head_dim=c.attention_head_dim,
            add_attention=c.attention,
            class_embed_type="identity",
        )
        E = c.time_embed_dim
        self.text_mlp = nn.Sequential(nn.Linear(c.text_dim, E), nn.SiLU(), nn.Linear(E, E))  # (B, D) -> (B, E)

    def forward(self, x: torch.Tensor, steps: torch.Tensor, text: torch.Tensor) -> torch.Tensor:
        return self.unet(x, steps, class_labels=self.text_mlp(text)).sample


class VideoDiffusionModel(nn.Module):
    """The video model (see the module docstring). `forward(batch) -> (loss, metrics)` for the training loop."""

    def __init__(self, config: VideoModelConfig) -> None:
        super().__init__()
        self.config = c = config
        self.net = Denoiser(config)
        # The learned "no instruction" embedding (classifier-free guidance), in the instruction's space.
        self.null_text = nn.Parameter(torch.zeros(c.text_dim))
        # The averaged copy that samples (use_ema); never trained directly.
        self.ema = copy.deepcopy(self.net).requires_grad_(False) if c.use_ema else None
        if c.use_ema:
            self.register_buffer("ema_null_text", torch.zeros(c.text_dim))  # (D,) the null embedding's average
        else:
            self.ema_null_text = None
        self.register_buffer("ema_step", torch.zeros((), dtype=torch.long))  # EMA updates so far
        self.train_scheduler, _ = schedulers(config)
        self.register_buffer("alphas_cumprod", self.train_scheduler.alphas_cumprod.clone().float(), persistent=False)

    def num_parameters(self) -> int:
        """Parameters of the denoiser that samples (the EMA copy not counted)."""
        return sum(p.numel() for p in self.net.parameters()) + self.null_text.numel()

    # -- training ------------------------------------------------------------------------------
    @torch.no_grad()
    def _update_ema(self) -> None:
        decay = ema_decay(int(self.ema_step), self.config)
        for avg, new in zip(self.ema.parameters(), self.net.parameters(), strict=True):
            avg.lerp_(new.detach(), 1 - decay)
        self.ema_null_text.lerp_(self.null_text.detach(), 1 - decay)
        self.ema_step += 1

    def _check_batch(self, batch: dict[str, torch.Tensor]) -> None:
        c = self.config
        s, N = c.image_size, c.num_frames
        cond, frames, text = batch.get("cond"), batch.get("frames"), batch.get("text_emb")
        if cond is None or cond.ndim != 4 or tuple(cond.shape[1:]) != (3, s, s):
            raise ValueError(
                f"batch 'cond' must be (B, 3, {s}, {s}) in [0, 1], got {None if cond is None else tuple(cond.shape)}"
            )
        B = cond.shape[0]
        if frames is None or tuple(frames.shape) != (B, N, 3, s, s):
            raise ValueError(
                f"batch 'frames' must be (B, N, 3, s, s) = {(B, N, 3, s, s)}, got "
                f"{None if frames is None else tuple(frames.shape)}"
            )
        if text is None or tuple(text.shape) != (B, c.text_dim):
            raise ValueError(
                f"batch 'text_emb' must be (B, {c.text_dim}), got {None if text is None else tuple(text.shape)}"
            )

    def loss_terms(self, batch: dict[str, torch.Tensor], generator: torch.Generator | None = None) -> dict:
        """The training loss of a batch ("cond" (B, 3, s, s), "frames" (B, N, 3, s, s) in [0, 1], "text_emb" (B, D))
        at uniformly drawn steps: {"loss" (weighted), "v_mse" (unweighted), "steps"}."""
        self._check_batch(batch)
        c = self.config
        cond = batch["cond"] * 2 - 1  # (B, 3, s, s) in [-1, 1]
        x0 = (batch["frames"] * 2 - 1).flatten(1, 2)  # (B, 3N, s, s)
        B = x0.shape[0]
        noise = torch.randn(x0.shape, generator=generator, dtype=x0.dtype)
        steps = torch.randint(0, c.train_timesteps, (B,), generator=generator)
        drop = torch.rand(B, generator=generator) < c.text_drop_prob  # (B,) instruction dropped
        text = torch.where(drop[:, None], self.null_text.expand(B, -1), batch["text_emb"].to(x0.dtype))
        noisy = self.train_scheduler.add_noise(x0, noise, steps)
        target = self.train_scheduler.get_velocity(x0, noise, steps)  # v
        pred = self.net(torch.cat([cond, noisy], dim=1), steps, text)  # (B, 3N, s, s)
        per_sample = (pred.float() - target.float()).pow(2).mean(dim=(1, 2, 3))  # (B,)
        if c.min_snr_gamma > 0:
            abar = self.alphas_cumprod[steps]
            snr = abar / (1 - abar)
            weight = snr.clamp(max=c.min_snr_gamma) / (snr + 1)  # min-SNR-gamma for v-prediction
        else:
            weight = torch.ones_like(per_sample)
        return {"loss": (weight * per_sample).mean(), "v_mse": per_sample.mean(), "steps": steps}

    def forward(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        if self.ema is not None and self.training and torch.is_grad_enabled():
            # the average of the weights after every optimizer step so far (one step behind the live ones)
            self._update_ema()
        terms = self.loss_terms(batch)
        return terms["loss"], {"loss": terms["loss"].item(), "v_mse": terms["v_mse"].item()}

    # -- sampling ------------------------------------------------------------------------------
    @torch.no_grad()
    def sample(
        self,
        cond: torch.Tensor,
        text_emb: torch.Tensor,
        steps: int | None = None,
        guidance_scale: float | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """cond (B, 3, s, s) in [0, 1] (any other side is area-resized), text_emb (B, D) -> the predicted frames
        (B, N, 3, s, s) in [0, 1], by DDIM (eta 0) from noise drawn with `generator`; the EMA weights when kept."""
        c = self.config
        steps = steps or c.sample_steps
        scale = c.guidance_scale if guidance_scale is None else guidance_scale
        net, null = (self.ema, self.ema_null_text) if self.ema is not None else (self.net, self.null_text)
        cond = resize_frames(cond.float(), c.image_size) * 2 - 1  # (B, 3, s, s)
        B = cond.shape[0]
        _, ddim = schedulers(c)
        ddim.set_timesteps(steps)
        x = torch.randn(B, 3 * c.num_frames, c.image_size, c.image_size, generator=generator)
        text = text_emb.float()
        guided = scale != 1.0
        if guided:  # one batch: [conditional; unconditional]
            cond, text = torch.cat([cond, cond]), torch.cat([text, null.expand(B, -1)])
        was_training = self.training
        self.eval()
        try:
            for t in ddim.timesteps:
                inp = torch.cat([cond, torch.cat([x, x]) if guided else x], dim=1)
                pred = net(inp, t.expand(inp.shape[0]), text)
                if guided:
                    conditional, unconditional = pred.chunk(2)
                    pred = unconditional + scale * (conditional - unconditional)
                x = ddim.step(pred, t, x, eta=0.0).prev_sample
        finally:
            self.train(was_training)
        return ((x.clamp(-1, 1) + 1) / 2).view(B, c.num_frames, 3, c.image_size, c.image_size)

    def sampler(self) -> VideoDiffusionModel:
        """A copy without the EMA copy whose weights are the averaged ones (what a policy samples with)."""
        config = VideoModelConfig.from_dict({**self.config.to_dict(), "use_ema": False})
        out = VideoDiffusionModel(config)
        source = self.ema if self.ema is not None else self.net
        out.net.load_state_dict(source.state_dict())
        with torch.no_grad():
            out.null_text.copy_(self.ema_null_text if self.ema is not None else self.null_text)
        out.ema_step.copy_(self.ema_step)
        return out.eval()


class GoalConditionedNet(nn.Module):
    """BC's network with the goal as one more view and a done output (see the module docstring)."""

    def __init__(self, config: UniPiPolicyConfig) -> None:
        super().__init__()
        self.config = config
        self.policy = TrackPolicy(config.network_config())

    def with_goal(self, images: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """images (N, V, 3, S, S), goal (N, 3, s, s) in [0, 1] -> (N, V + 1, 3, S, S), the goal upsampled (bilinear)."""
        S = images.shape[-1]
        up = (
            goal
            if goal.shape[-1] == S
            else F.interpolate(goal.to(images.dtype), size=(S, S), mode="bilinear", align_corners=False)
        )
        return torch.cat([images, up.to(images.dtype).unsqueeze(1)], dim=1)

    def encode(self, images: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """One frame each: images (N, V, 3, S, S), goal (N, 3, s, s) -> (N, Dt)."""
        return self.policy.encode_frames(self.with_goal(images, goal), None, None)

    def decode(self, frames: torch.Tensor, proprio: torch.Tensor | None) -> torch.Tensor:
        """frames (B, T, Dt) from `encode`, proprio (B, T, P) -> (B, T, A + 1): the actions, then done."""
        return self.policy.decode_actions(frames, proprio, None)

    def forward(self, images: torch.Tensor, goal: torch.Tensor, proprio: torch.Tensor | None) -> torch.Tensor:
        """images (B, T, V, 3, S, S), goal (B, 3, s, s), proprio (B, T, P) -> (B, T, A + 1)."""
        B, T = images.shape[:2]
        frames = self.encode(images.flatten(0, 1), goal.repeat_interleave(T, dim=0)).view(B, T, -1)
        return self.decode(frames, proprio.to(frames.dtype) if proprio is not None else None)
