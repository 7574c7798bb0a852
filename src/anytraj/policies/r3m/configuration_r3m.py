"""Configuration of R3M-finetune (Nair et al. 2023; paper section 4.1; DESIGN.md section 8).

Two models share one image encoder, a ResNet-18-style network written here (torchvision cannot be
installed): `R3MConfig` is its pre-training model (the encoder, the language-alignment MLP and the
loss weights of the R3M objective), `R3MPolicyConfig` is the BC policy with that encoder in place of
its patch encoder.

Width: ResNet-18's base width is 64 channels (stages 64/128/256/512). At 128 px a full-width encoder
costs ~1.2 GFLOP per image forward and a `small` BC step encodes 32 x 5 frames x 2 views = 320
images: far more than BC's whole step on this 2-core CPU. Measured here (fp32, forward + backward of
a batch of 32 at 128 px, one thread): base width 8 made the policy step 1.13x BC's, width 16 2.3x;
in the training loop (data loading included) width 8 ran 2.2 s per step against BC's 2.0 s (1.11x).
So the default is width 8 (stages 8/16/32/64, a 64-wide embedding, 0.18 M parameters). The tokens
are fewer than BC's patches (16 vs 64 per view at 128 px), which pays for part of the convolutions.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from anytraj.config_io import dataclass_from_dict
from anytraj.policies.common.configuration_track_policy import TrackPolicyConfig

# The encoder's total stride: stem conv (2) x max-pool (2) x three strided stages (2 each).
ENCODER_STRIDE = 32


@dataclass
class R3MConfig:
    """The R3M pre-training model: encoder + language-alignment scorer + loss weights."""

    # Side of the square input images (float (B, 3, S, S) in [0, 1], normalized inside); multiple of 32.
    image_size: int = 128
    # Base width of the ResNet-18-style encoder: stages of width, 2x, 4x, 8x channels, two BasicBlocks
    # each. The embedding is the global average of the last map: 8 * width values.
    width: int = 8
    # Width of the instruction embedding (384 for all-MiniLM-L6-v2).
    text_dim: int = 384
    # Hidden width of the language-alignment MLP that scores (first frame, frame t, instruction).
    lang_hidden: int = 256
    # Loss weights: time-contrastive InfoNCE, video-language alignment, and the L1 and L2 penalties on
    # the embedding (R3M: 1e-5 each).
    tcn_weight: float = 1.0
    lang_weight: float = 1.0
    l1_weight: float = 1e-5
    l2_weight: float = 1e-5

    def __post_init__(self) -> None:
        for name in ("image_size", "width", "text_dim", "lang_hidden"):
            if getattr(self, name) <= 0:
                raise ValueError(f"R3MConfig.{name} must be > 0, got {getattr(self, name)}")
        if self.image_size % ENCODER_STRIDE:
            raise ValueError(
                f"image_size {self.image_size} must be a multiple of {ENCODER_STRIDE} (the encoder's stride)"
            )
        if self.width % 8:
            raise ValueError(
                f"width {self.width} must be a multiple of 8 (GroupNorm with 4 groups needs a few channels per group)"
            )
        for name in ("tcn_weight", "lang_weight", "l1_weight", "l2_weight"):
            if getattr(self, name) < 0:
                raise ValueError(f"R3MConfig.{name} must be >= 0, got {getattr(self, name)}")

    @property
    def embed_dim(self) -> int:
        return 8 * self.width

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> R3MConfig:
        return dataclass_from_dict(cls, d)


@dataclass
class R3MPolicyConfig(TrackPolicyConfig):
    """BC's network (every TrackPolicyConfig field) with the R3M encoder as each view's image encoder.

    Each view's image tokens are the cells of the encoder's last map, (image_size / 32)^2 per view
    (16 at 128 px), each projected from 8 * encoder_width to spatial_dim; `patch_size` and
    `stem_channels` are not read."""

    # Base width of the encoder; must be the pre-trained encoder's (taken from its checkpoint).
    encoder_width: int = 8

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.encoder_width <= 0 or self.encoder_width % 8:
            raise ValueError(f"encoder_width must be a positive multiple of 8, got {self.encoder_width}")
        if self.image_size % ENCODER_STRIDE:
            raise ValueError(
                f"image_size {self.image_size} must be a multiple of {ENCODER_STRIDE} (the encoder's stride)"
            )

    @property
    def num_patches(self) -> int:
        """Image tokens per view: the cells of the encoder's last map."""
        return (self.image_size // ENCODER_STRIDE) ** 2

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> R3MPolicyConfig:
        return dataclass_from_dict(cls, d)


# "small": the CPU default; "tiny": the end-to-end tests.
R3M_PRESETS: dict[str, dict[str, Any]] = {
    "small": {},
    "tiny": {"lang_hidden": 32},
}


def r3m_config_from_preset(name: str, **overrides: Any) -> R3MConfig:
    if name not in R3M_PRESETS:
        raise ValueError(f"unknown R3M preset {name!r}; presets: {sorted(R3M_PRESETS)}")
    return R3MConfig.from_dict({**R3M_PRESETS[name], **overrides})
