"""The Diffusion Policy network: BC's (or ATM's) spatial encoder + a conditional 1-D U-Net denoiser.

B = batch, F = observation frames (frame_history, 2), V = views, K = points per view, L = track
length used, Dt = the encoder's output width, P = proprio width, H = pred_horizon, A = action width.

    per frame      `TrackPolicy.encode_frames` (the BC / ATM spatial encoder)             (B, F, Dt)
    condition      [frame encodings, proprio] of the F frames, flattened                 (B, F * (Dt + P))
                   + ATM-DP (late_fusion): Linear of the newest frame's encoded tracks    (B, Dt)
    denoiser       ConditionalUnet1D over the chunk of H actions in [-1, 1]               (B, H, A)

The encoder is built as a `TrackPolicy` and its temporal decoder and action head are removed: DP
replaces them, so only the modules DP runs hold parameters. Actions arrive normalized with the
policy's mean/std normalizer (outside the network, like every policy's) and are mapped into [-1, 1]
with the min/max of the training actions (buffers saved with the weights), as Chi et al. normalize.
"""

from __future__ import annotations

import torch
from torch import nn

from anytraj.policies.atm.modeling_atm import TrackPolicy
from anytraj.policies.dp.configuration_dp import DiffusionPolicyConfig
from anytraj.policies.dp.unet1d import ConditionalUnet1D

# What DP replaces of the track policy (removed after it is built).
_TEMPORAL_PARTS = ("action_cls", "proprio_proj", "temporal_pos", "temporal_blocks", "temporal_ln", "action_head")


class DiffusionPolicyNet(nn.Module):
    """Observation encoder + condition + denoiser (see the module docstring)."""

    def __init__(self, config: DiffusionPolicyConfig) -> None:
        super().__init__()
        self.config = c = config
        self.encoder = TrackPolicy(config.encoder_config())
        for name in _TEMPORAL_PARTS:
            if hasattr(self.encoder, name):
                delattr(self.encoder, name)
        Dt = c.temporal_dim
        self.late_tracks = c.late_fusion and not c.bc_mode  # BC's tracks are zeros: nothing to condition on
        if self.late_tracks:
            self.track_proj = nn.Linear(c.late_fusion_dim, Dt)  # (B, V*K*L*2) -> (B, Dt)
        per_frame = Dt + (c.proprio_dim if c.use_proprio else 0)
        self.cond_dim = c.frame_history * per_frame + (Dt if self.late_tracks else 0)
        self.unet = ConditionalUnet1D(c.action_dim, self.cond_dim, c.unet_dims, c.step_embed_dim, c.kernel_size,
                                      c.norm_groups)  # fmt: skip
        # [-1, 1] <-> mean/std-normalized actions; set from the training actions by `set_action_range`
        self.register_buffer("action_low", -torch.ones(c.action_dim))  # (A,)
        self.register_buffer("action_high", torch.ones(c.action_dim))  # (A,)

    def set_action_range(self, low: torch.Tensor, high: torch.Tensor) -> None:
        """The per-dimension range (in normalized units) that maps to [-1, 1]; a constant dimension gets width 2e-3."""
        centre, half = (high + low) / 2, ((high - low) / 2).clamp(min=1e-3)
        self.action_low.copy_(centre - half)
        self.action_high.copy_(centre + half)

    def to_unit(self, actions: torch.Tensor) -> torch.Tensor:
        """(..., A) normalized actions -> [-1, 1]."""
        return 2 * (actions - self.action_low) / (self.action_high - self.action_low) - 1

    def from_unit(self, x: torch.Tensor) -> torch.Tensor:
        """(..., A) in [-1, 1] -> normalized actions."""
        return (x + 1) / 2 * (self.action_high - self.action_low) + self.action_low

    def encode_frames(self, images: torch.Tensor, tracks: torch.Tensor, text_emb: torch.Tensor | None) -> torch.Tensor:
        """images (N, V, 3, S, S) in [0, 1], encoded tracks (N, V, K, L, 2), text_emb (N, D_text) (bc_mode) -> (N, Dt)."""
        text = self.encoder.text_token(text_emb) if self.config.bc_mode else None  # (N, 1, Ds)
        return self.encoder.encode_frames(images, tracks, text)

    def condition(self, frames: torch.Tensor, proprio: torch.Tensor | None, tracks: torch.Tensor) -> torch.Tensor:
        """frames (B, F, Dt), proprio (B, F, P) (use_proprio), the newest frame's encoded tracks (B, V, K, L, 2)
        -> the U-Net's global condition (B, cond_dim)."""
        parts = [frames]
        if self.config.use_proprio:
            parts.append(proprio.to(frames.dtype))
        cond = torch.cat(parts, dim=-1).flatten(1)  # (B, F * (Dt + P))
        if self.late_tracks:
            cond = torch.cat([cond, self.track_proj(tracks.flatten(1))], dim=-1)  # (B, cond_dim)
        return cond

    def denoise(self, noisy: torch.Tensor, steps: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """(B, H, A) noisy chunk in [-1, 1], (B,) diffusion steps, (B, cond_dim) -> (B, H, A) predicted noise."""
        return self.unet(noisy, steps, cond)


def ema_decay(step: int, config: DiffusionPolicyConfig) -> float:
    """diffusers' EMAModel decay after `step` updates: 1 - (1 + step / inv_gamma)^-power, in [0, max_decay]."""
    if step <= 0:
        return 0.0
    decay = 1 - (1 + step / config.ema_inv_gamma) ** -config.ema_power
    return min(max(decay, 0.0), config.ema_max_decay)


@torch.no_grad()
def ema_update(average: nn.Module, model: nn.Module, decay: float) -> None:
    """average <- decay * average + (1 - decay) * model, for every parameter; buffers copied."""
    for avg, new in zip(average.parameters(), model.parameters(), strict=True):
        avg.lerp_(new.detach(), 1 - decay)
    for avg, new in zip(average.buffers(), model.buffers(), strict=True):
        avg.copy_(new)
