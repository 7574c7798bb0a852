"""The Diffusion Policy network: an observation encoder + a conditional 1-D U-Net denoiser.

B = batch, F = observation frames (frame_history, 2), V = views, K = points per view, L = track
length used, De = one frame's encoding (`frame_dim`), P = proprio width, H = pred_horizon,
A = action width, Dr = resnet_feature_dim.

    per frame      resnet18_gn: one ResNet18GN per view, concatenated               (B, F, De = V * Dr)
                   track_policy: `TrackPolicy.encode_frames` (BC's / ATM's ViT)      (B, F, De = Dt)
    condition      [frame encodings, proprio] of the F frames, flattened            (B, F * (De + P))
                   + resnet18_gn: Linear of the instruction embedding               (B, Dr)
                   + ATM-DP (late_fusion): Linear of the newest frame's tracks      (B, Dr | Dt)
    denoiser       ConditionalUnet1D over the chunk of H actions in [-1, 1]         (B, H, A)

The ViT encoder is built as a `TrackPolicy` and its temporal decoder and action head are removed: DP
replaces them, so only the modules DP runs hold parameters (its text token carries the instruction,
in bc_mode). Under the ResNet the instruction joins the condition once per window, as Chi et al.'s
low-dimensional inputs do. Actions arrive normalized with the
policy's mean/std normalizer (outside the network, like every policy's) and are mapped into [-1, 1]
with the min/max of the training actions (buffers saved with the weights), as Chi et al. normalize.
"""

from __future__ import annotations

import torch
from torch import nn

from anytraj.policies.common.modeling_track_policy import TrackPolicy, check_policy_batch, policy_tracks
from anytraj.policies.dp.configuration_dp import DiffusionPolicyConfig
from anytraj.policies.dp.resnet_gn import ResNet18GN
from anytraj.policies.dp.unet1d import ConditionalUnet1D

# What DP replaces of the track policy (removed after it is built).
_TEMPORAL_PARTS = ("action_cls", "proprio_proj", "temporal_pos", "temporal_blocks", "temporal_ln", "action_head")


class DiffusionPolicyNet(nn.Module):
    """Observation encoder + condition + denoiser (see the module docstring)."""

    def __init__(self, config: DiffusionPolicyConfig) -> None:
        super().__init__()
        self.config = c = config
        if c.resnet:
            self.view_encoders = nn.ModuleList(
                [ResNet18GN(c.resnet_width, c.resnet_keypoints, c.resnet_feature_dim) for _ in range(c.num_views)]
            )
            self.text_proj = nn.Linear(c.text_dim, c.resnet_feature_dim)  # (B, D_text) -> (B, Dr)
        else:
            self.encoder = TrackPolicy(config.encoder_config())
            for name in _TEMPORAL_PARTS:
                if hasattr(self.encoder, name):
                    delattr(self.encoder, name)
        extra = c.resnet_feature_dim if c.resnet else c.temporal_dim  # width of the text and track conditions
        self.late_tracks = c.late_fusion and not c.bc_mode  # BC's tracks are zeros: nothing to condition on
        if self.late_tracks:
            self.track_proj = nn.Linear(c.late_fusion_dim, extra)  # (B, V*K*L*2) -> (B, Dr | Dt)
        per_frame = c.frame_dim + (c.proprio_dim if c.use_proprio else 0)
        self.cond_dim = c.frame_history * per_frame + (extra if c.resnet else 0) + (extra if self.late_tracks else 0)
        self.unet = ConditionalUnet1D(
            c.action_dim, self.cond_dim, c.unet_dims, c.step_embed_dim, c.kernel_size, c.norm_groups
        )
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

    def check_batch(self, batch: dict[str, torch.Tensor]) -> None:
        """A clear error for a window batch that does not fit (images, proprio, tracks, text_emb)."""
        c = self.config
        check_policy_batch(c, batch, with_actions=False)
        text = batch.get("text_emb")
        if c.resnet and (text is None or tuple(text.shape) != (batch["images"].shape[0], c.text_dim)):
            found = "none" if text is None else tuple(text.shape)
            raise ValueError(
                f"batch 'text_emb' must be (B, text_dim) = ({batch['images'].shape[0]}, {c.text_dim}) "
                f"(the ResNet encoder conditions on the instruction), got {found}"
            )

    def policy_tracks(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """The batch's tracks as the condition reads them (B, T, V, K, L, 2); zeros in bc_mode."""
        return policy_tracks(self.config, batch)

    def encode_frames(self, images: torch.Tensor, tracks: torch.Tensor, text_emb: torch.Tensor | None) -> torch.Tensor:
        """images (N, V, 3, S, S) in [0, 1], encoded tracks (N, V, K, L, 2) (the ViT's early fusion),
        text_emb (N, D_text) (the ViT's bc_mode token) -> (N, De)."""
        if self.config.resnet:
            return torch.cat([enc(images[:, v]) for v, enc in enumerate(self.view_encoders)], dim=-1)  # (N, V*Dr)
        text = self.encoder.text_token(text_emb) if self.config.bc_mode else None  # (N, 1, Ds)
        return self.encoder.encode_frames(images, tracks, text)

    def condition(
        self, frames: torch.Tensor, proprio: torch.Tensor | None, tracks: torch.Tensor, text_emb: torch.Tensor | None
    ) -> torch.Tensor:
        """frames (B, F, De), proprio (B, F, P) (use_proprio), the newest frame's encoded tracks (B, V, K, L, 2),
        text_emb (B, D_text) (read under the ResNet) -> the U-Net's global condition (B, cond_dim)."""
        parts = [frames]
        if self.config.use_proprio:
            parts.append(proprio.to(frames.dtype))
        cond = torch.cat(parts, dim=-1).flatten(1)  # (B, F * (De + P))
        if self.config.resnet:
            cond = torch.cat([cond, self.text_proj(text_emb.to(cond.dtype))], dim=-1)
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
