"""Configuration of the track-guided policy (paper section 3.2 + appendix "Policy Architecture"; DESIGN.md section 7).

The defaults are the "paper" preset. The paper gives the structure (ViT-T policy of LIBERO / ViLT:
spatial encoder per timestep, causally masked temporal decoder, MLP action head with late track
fusion) and the training table (frame stack 10, 32 grid points, track length 16); the widths and
depths below are those of the official ATM code's policy config (`conf/train_bc/libero_vilt.yaml`):
128-wide spatial transformer (7 layers, 8 heads of 120, MLP 256), downsampled to a 64-wide temporal
transformer (4 layers, 6 heads of 64, MLP 256), a conv stem (7 x 7, stride 2, 64 channels) then
8 px patches (= 16 px of the input: 64 tokens per 128 px view), and a 2 x 1024 MLP head.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Literal

from anytraj.config_io import dataclass_from_dict


@dataclass
class TrackPolicyConfig:
    """Every shape and width of `TrackPolicy`; `to_dict()` is what a checkpoint stores."""

    # -- observations --
    # Side of the square input images in pixels; images arrive as float (B, T, V, 3, S, S) in [0, 1]
    # and are normalized inside the model with ImageNet mean/std.
    image_size: int = 128
    # V, the number of camera views (e.g. third-person + wrist). Each view has its own patch encoder.
    num_views: int = 2
    # Input pixels per patch side: (image_size / patch_size)^2 image tokens per view (64 at the defaults).
    patch_size: int = 16
    # Channels of the conv stem (Conv2d 7 x 7, stride 2 + GroupNorm + ReLU) in front of the patch
    # projection, as in the official PatchEncoder; the projection then uses patch_size / 2 patches on the
    # half-resolution feature map. 0 = no stem: a plain Conv2d(3, D, patch_size, stride=patch_size).
    stem_channels: int = 64
    # T, the most timesteps (frames) in one window (the paper's frame stack). A batch may hold fewer
    # (e.g. the first steps of an episode in closed loop), never more.
    frame_history: int = 10
    # Proprioception width P (normalized outside the model). 8 = Meta-World joint_states (7) +
    # gripper_states (1), the official policy's proprio keys; LIBERO's are 7 + 2 = 9.
    proprio_dim: int = 8
    # Action width A (Meta-World: 4; LIBERO: 7). Actions are normalized outside the model.
    action_dim: int = 4
    # Width of the instruction embedding (384 for all-MiniLM-L6-v2); only read in bc_mode.
    text_dim: int = 384

    # -- tracks (predicted by the frozen track transformer) --
    # K, points per view: the fixed grid the policy is trained with (paper: 32).
    num_points: int = 32
    # Steps per predicted track in the batch (the track transformer's horizon H).
    track_horizon: int = 16
    # L, the first L of the track_horizon steps that the policy uses (paper ablation: 4, 8, 16).
    track_length: int = 16
    # How the tracks enter the network. "absolute": the normalized positions as predicted. "relative":
    # step 0 carries the point's current position centred on the image (p_0 - 0.5), steps 1.. its
    # motion (p_l - p_0) * track_motion_scale. The grid is fixed, so in absolute form the motion is a
    # ~0.02 ripple on ~0.5 constants: measured on mw3 (demo scale), an ATM policy fed absolute tracks
    # fitted worse than BC (held-out action MSE 0.48 vs 0.34) and barely reacted to the motion
    # (0.50 with every point held still).
    track_encoding: Literal["absolute", "relative"] = "relative"
    # Motion multiplier of the relative encoding: 10 maps a typical 1-13 px move at 128 px to ~0.1-1.
    track_motion_scale: float = 10.0

    # -- spatial encoder (one transformer over the tokens of one timestep, shared over time) --
    # Token width of the spatial encoder.
    spatial_dim: int = 128
    # Number of spatial transformer blocks.
    spatial_depth: int = 7
    # Attention heads per spatial block.
    spatial_heads: int = 8
    # Width of one attention head; the attention's inner width is heads * head_dim (the official
    # LIBERO/ATM transformer uses 8 x 120 = 960 on a 128-wide stream). 0 = spatial_dim // spatial_heads.
    spatial_head_dim: int = 120
    # MLP hidden width = spatial_mlp_ratio * spatial_dim (official: 256 = 2 x 128).
    spatial_mlp_ratio: float = 2.0

    # -- temporal decoder (causal over timesteps) --
    # Token width of the temporal decoder; the spatial CLS output is projected from spatial_dim to it
    # (a Linear, identity when the widths are equal).
    temporal_dim: int = 64
    # Number of temporal transformer blocks.
    temporal_depth: int = 4
    # Attention heads per temporal block.
    temporal_heads: int = 6
    # Width of one attention head (official: 6 x 64 = 384 on a 64-wide stream). 0 = temporal_dim // temporal_heads.
    temporal_head_dim: int = 64
    # MLP hidden width = temporal_mlp_ratio * temporal_dim (official: 256 = 4 x 64).
    temporal_mlp_ratio: float = 4.0

    # Dropout on attention weights, attention output and MLP output of both transformers (training only).
    dropout: float = 0.1

    # -- action head --
    # Hidden width of the action MLP (official: 1024).
    head_hidden: int = 1024
    # Hidden layers of the action MLP (Linear + ReLU each, then a Linear to action_dim; official: 2).
    head_layers: int = 2

    # -- variants (paper ablations and the BC baseline) --
    # Track tokens (one per point per view) in the spatial encoder's input.
    early_fusion: bool = True
    # The flattened current tracks (V * K * L * 2 values) concatenated to the action head's input.
    late_fusion: bool = True
    # One proprio token per timestep in the temporal decoder (omitted when False: "proprio" is not read).
    use_proprio: bool = True
    # The BC baseline (DESIGN.md 7): the same network with every track input replaced by zeros (the
    # batch's "tracks" is never read) and one instruction token (from "text_emb") in the spatial encoder.
    bc_mode: bool = False

    def __post_init__(self) -> None:
        positive = ("image_size", "num_views", "patch_size", "frame_history", "proprio_dim", "action_dim", "text_dim")
        positive += ("num_points", "track_horizon", "track_length", "spatial_dim", "spatial_depth", "spatial_heads")
        positive += ("temporal_dim", "temporal_depth", "temporal_heads", "head_hidden")
        for name in positive:
            if getattr(self, name) <= 0:
                raise ValueError(f"TrackPolicyConfig.{name} must be > 0, got {getattr(self, name)}")
        for name in ("stem_channels", "spatial_head_dim", "temporal_head_dim", "head_layers"):
            if getattr(self, name) < 0:
                raise ValueError(f"TrackPolicyConfig.{name} must be >= 0, got {getattr(self, name)}")
        for name in ("spatial_mlp_ratio", "temporal_mlp_ratio"):
            if getattr(self, name) <= 0:
                raise ValueError(f"TrackPolicyConfig.{name} must be > 0, got {getattr(self, name)}")
        if self.image_size % self.patch_size:
            raise ValueError(f"image_size {self.image_size} is not a multiple of patch_size {self.patch_size}")
        if self.stem_channels and self.patch_size % 2:
            raise ValueError(f"patch_size {self.patch_size} must be even with a conv stem (stride 2)")
        if self.stem_channels and self.stem_channels % 8:
            raise ValueError(f"stem_channels {self.stem_channels} must be a multiple of 8 (GroupNorm with 8 groups)")
        if self.track_length > self.track_horizon:
            raise ValueError(f"track_length {self.track_length} exceeds track_horizon {self.track_horizon}")
        if not self.spatial_head_dim and self.spatial_dim % self.spatial_heads:
            raise ValueError(f"spatial_dim {self.spatial_dim} is not divisible by spatial_heads {self.spatial_heads}")
        if not self.temporal_head_dim and self.temporal_dim % self.temporal_heads:
            raise ValueError(
                f"temporal_dim {self.temporal_dim} is not divisible by temporal_heads {self.temporal_heads}"
            )
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout}")
        if self.track_encoding not in ("absolute", "relative"):
            raise ValueError(f"track_encoding must be 'absolute' or 'relative', got {self.track_encoding!r}")

    @property
    def num_patches(self) -> int:
        """Image tokens per view: (image_size / patch_size)^2."""
        return (self.image_size // self.patch_size) ** 2

    @property
    def num_spatial_tokens(self) -> int:
        """Spatial encoder sequence length: CLS + image tokens of all views (+ track tokens) (+ text token)."""
        n = 1 + self.num_views * self.num_patches
        n += self.num_views * self.num_points if self.early_fusion else 0
        return n + (1 if self.bc_mode else 0)

    @property
    def tokens_per_step(self) -> int:
        """Temporal decoder tokens per timestep: action CLS, spatial CLS (, proprio)."""
        return 3 if self.use_proprio else 2

    @property
    def late_fusion_dim(self) -> int:
        """Track values concatenated to the action head's input: V * K * L * 2 (0 without late fusion)."""
        return self.num_views * self.num_points * self.track_length * 2 if self.late_fusion else 0

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrackPolicyConfig:
        """Build from a dict (e.g. a checkpoint's config.json); unknown fields and wrong types raise ValueError."""
        return dataclass_from_dict(cls, d)


# Field overrides on top of the defaults. "paper" = the official ATM policy's widths (the defaults);
# "small" = the CPU default for this machine (no conv stem, one narrow width for both transformers,
# 5 frames of history: a training step costs linearly in frames, and at 10 frames the small policy
# trained at 15 samples/s vs 38 at 5 (batch 32, one thread, measured 2026-12-12), too slow for
# several policies per benchmark on 2 cores).
PRESETS: dict[str, dict[str, Any]] = {
    "paper": {},
    "small": {
        "frame_history": 5,
        "stem_channels": 0,
        "spatial_dim": 64,
        "spatial_depth": 2,
        "spatial_heads": 4,
        "spatial_head_dim": 0,
        "spatial_mlp_ratio": 4.0,
        "temporal_dim": 64,
        "temporal_depth": 2,
        "temporal_heads": 4,
        "temporal_head_dim": 0,
        "head_hidden": 256,
    },
}
# "tiny": trains in seconds, for the end-to-end tests (every policy built on this network takes it too).
PRESETS["tiny"] = {**PRESETS["small"], "spatial_dim": 32, "spatial_depth": 1, "spatial_heads": 2, "temporal_dim": 32,
                   "temporal_depth": 1, "temporal_heads": 2, "head_hidden": 64, "frame_history": 2, "dropout": 0.0}  # fmt: skip


def policy_config_from_preset(name: str, **overrides: Any) -> TrackPolicyConfig:
    """A preset's config with `overrides` applied, e.g. `policy_config_from_preset("small", bc_mode=True)`."""
    if name not in PRESETS:
        raise ValueError(f"unknown track policy preset {name!r}; presets: {sorted(PRESETS)}")
    return TrackPolicyConfig.from_dict({**PRESETS[name], **overrides})
