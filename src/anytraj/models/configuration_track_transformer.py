"""Configuration of the track transformer (paper section 3.1 + appendix; DESIGN.md section 6).

The defaults are the paper's ("paper" preset): 128 px image in 16 px patches (64 tokens), one
instruction token, 32 points x 16 steps in track patches of 4 (128 tokens) = 193 tokens, a
384-wide, 8-deep, 8-head transformer.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Literal

from anytraj.config_io import dataclass_from_dict

TRACK_LOSSES = ("mse", "l1")


@dataclass
class TrackTransformerConfig:
    """Every shape and loss weight of `TrackTransformer`; `to_dict()` is what a checkpoint stores."""

    # -- image input --
    # Side of the square input image in pixels; images arrive as float (B, in_channels, S, S) in [0, 1].
    image_size: int = 128
    # Side of a square image patch; (image_size / patch_size)^2 image tokens (64 at the defaults).
    patch_size: int = 16
    # Image channels (3 = RGB, normalized inside the model with ImageNet mean/std).
    in_channels: int = 3

    # -- track input --
    # K, the number of query points per sample the model is built for. The network itself has no
    # per-point parameters (it is permutation-equivariant over points), so any K works at run time;
    # this sets the nominal token count.
    num_points: int = 32
    # H, track length: positions at t..t+H-1, the query position t included.
    horizon: int = 16
    # Steps per track token: each point's H steps become H / track_patch_size tokens.
    track_patch_size: int = 4

    # -- transformer --
    # Token width.
    dim: int = 384
    # Number of transformer blocks.
    depth: int = 8
    # Attention heads per block (dim must be divisible by heads).
    heads: int = 8
    # MLP hidden width = mlp_ratio * dim.
    mlp_ratio: int = 4
    # Dropout on the attention output and the MLP output (training only).
    dropout: float = 0.2
    # Dropout on the attention weights themselves. Off by default: any value > 0 sends
    # scaled_dot_product_attention down its unfused math path on CPU, where drawing the mask
    # alone took a third of a training step (measured: small preset, batch 64, bf16).
    attn_dropout: float = 0.0

    # -- masking and inputs from elsewhere --
    # Fraction of image patches replaced by the learned mask token during training
    # (round(mask_ratio * num_patches) per sample, chosen at random).
    mask_ratio: float = 0.5
    # Width of the instruction embedding the text encoder produces (384 for all-MiniLM-L6-v2).
    text_dim: int = 384

    # -- loss --
    # Per-coordinate track error: "mse" (the paper's) or "l1". L1 is the median's loss: a point that
    # stays still in most windows is pulled to exactly zero offset, and the large wrist-camera
    # displacements no longer outweigh the small third-person ones quadratically.
    track_loss: Literal["mse", "l1"] = "mse"
    # Weight of the track loss in the total loss.
    track_loss_weight: float = 10.0
    # Weight of the masked-patch reconstruction MSE in the total loss.
    image_loss_weight: float = 1.0
    # Weight of a track-loss term at a step where the point is not visible (visible steps weigh 1).
    # The official ATM code never passed visibility to its loss (every step weighed 1).
    invisible_weight: float = 0.1

    def __post_init__(self) -> None:
        positive = ("image_size", "patch_size", "in_channels", "num_points", "horizon", "track_patch_size")
        positive += ("dim", "depth", "heads", "mlp_ratio", "text_dim")
        for name in positive:
            if getattr(self, name) <= 0:
                raise ValueError(f"TrackTransformerConfig.{name} must be > 0, got {getattr(self, name)}")
        if self.image_size % self.patch_size:
            raise ValueError(f"image_size {self.image_size} is not a multiple of patch_size {self.patch_size}")
        if self.horizon % self.track_patch_size:
            raise ValueError(f"horizon {self.horizon} is not a multiple of track_patch_size {self.track_patch_size}")
        if self.dim % self.heads:
            raise ValueError(f"dim {self.dim} is not divisible by heads {self.heads}")
        if self.dim % 4:
            raise ValueError(f"dim {self.dim} must be a multiple of 4 (2-D sin-cos position embedding)")
        if not 0.0 <= self.mask_ratio < 1.0:
            raise ValueError(f"mask_ratio must be in [0, 1), got {self.mask_ratio}")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout}")
        if not 0.0 <= self.attn_dropout < 1.0:
            raise ValueError(f"attn_dropout must be in [0, 1), got {self.attn_dropout}")
        if self.track_loss not in TRACK_LOSSES:
            raise ValueError(f"track_loss must be one of {TRACK_LOSSES}, got {self.track_loss!r}")
        for name in ("track_loss_weight", "image_loss_weight", "invisible_weight"):
            if getattr(self, name) < 0:
                raise ValueError(f"TrackTransformerConfig.{name} must be >= 0, got {getattr(self, name)}")

    @property
    def num_patches(self) -> int:
        """Image tokens: (image_size / patch_size)^2."""
        return (self.image_size // self.patch_size) ** 2

    @property
    def num_track_patches(self) -> int:
        """Track tokens per point: horizon / track_patch_size."""
        return self.horizon // self.track_patch_size

    @property
    def num_tokens(self) -> int:
        """Sequence length at num_points points: image tokens + 1 text token + track tokens."""
        return self.num_patches + 1 + self.num_points * self.num_track_patches

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrackTransformerConfig:
        """Build from a dict (e.g. a checkpoint's config.json); unknown fields and wrong types raise ValueError."""
        return dataclass_from_dict(cls, d)


# Field overrides on top of the defaults. "paper" = the paper's model (~15 M parameters);
# "small" = the CPU default for this machine.
PRESETS: dict[str, dict[str, Any]] = {
    "paper": {},
    # small: dim 128 / depth 4 trains at ~135 samples/s here (bf16, `anytraj bench tracks`), so an
    # mw10 epoch takes ~11 min. Its track loss weight is raised from the paper's 10: in normalized
    # coordinates the track MSE (~3e-3) is ~100x below the image loss, and in a short CPU run with
    # weight 10 the train track error stayed flat at ~6 px for 450 steps while the image loss fell
    # 3x (runs/tt_mw10_w10_aborted); 300 puts both terms on the same scale at the start.
    # It uses the L1 track loss: with MSE (2 epochs on mw10) the third-person view gained nothing on
    # moving points and static points drifted 1.6 px (docs/results/mw10/README.md); the L1 weight 50
    # again puts the track term (~0.02 per coordinate at the start) on the image loss's scale.
    "small": {"dim": 128, "depth": 4, "heads": 4, "dropout": 0.1, "track_loss": "l1", "track_loss_weight": 50.0},
}


def config_from_preset(name: str, **overrides: Any) -> TrackTransformerConfig:
    """A preset's config with `overrides` applied, e.g. `config_from_preset("small", depth=2)`."""
    if name not in PRESETS:
        raise ValueError(f"unknown track transformer preset {name!r}; presets: {sorted(PRESETS)}")
    return TrackTransformerConfig.from_dict({**PRESETS[name], **overrides})
