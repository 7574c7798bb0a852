"""Configuration of VPT (Baker et al. 2022; paper section 4.1; DESIGN.md 8): its policy and its inverse
dynamics model.

The policy is BC's network (`TrackPolicyConfig`) plus how an epoch mixes the labeled and the
pseudo-labeled windows (`VPTPolicyConfig.pseudo_ratio`).

VPT's IDM is non-causal: to label the action at step t it sees frames before and after t, through a
3-D conv stem (a temporal kernel over neighbouring frames), a per-frame CNN and a transformer without
a causal mask. This one is the same at CPU scale: a window of `context` frames on each side of t,
every camera view, and the proprio of each frame of the window (what the BC policy also reads).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from anytraj.config_io import dataclass_from_dict
from anytraj.policies.common.configuration_track_policy import TrackPolicyConfig


@dataclass
class VPTPolicyConfig(TrackPolicyConfig):
    """BC's network + the epoch's mix. An epoch always holds every labeled window once, as BC's does, so each
    labeled frame is seen as often per epoch as in BC whatever the mix."""

    # Pseudo-labeled windows per labeled window in one epoch, a different draw each epoch that cycles through
    # all of them (e.g. 1.0: half of every epoch is labeled). None: every pseudo-labeled window every epoch (the
    # first mw10 entries' mix: on mw10 an epoch is then ~4.6 BC epochs of compute).
    pseudo_ratio: float | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.pseudo_ratio is not None and not self.pseudo_ratio > 0:
            raise ValueError(f"VPTPolicyConfig.pseudo_ratio must be > 0 or None, got {self.pseudo_ratio}")

    def to_dict(self) -> dict[str, Any]:
        # None is left out: a config of the first entries' mix hashes as BC's config class did for them
        d = super().to_dict()
        if d["pseudo_ratio"] is None:
            del d["pseudo_ratio"]
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> VPTPolicyConfig:
        return dataclass_from_dict(cls, d)


@dataclass
class InverseDynamicsConfig:
    """Every shape and width of `InverseDynamicsModel`; `to_dict()` is what its checkpoint stores."""

    # -- inputs --
    # Side of the square images in pixels (float (B, W + 2, V, 3, S, S) in [0, 1], normalized inside).
    image_size: int = 128
    # V, camera views; each has its own conv encoder.
    num_views: int = 2
    # Frames on each side of t: the window is t - context .. t + context (W = 2 * context + 1 frames);
    # the stem's temporal kernel reads one more frame on each side (W + 2 images per view).
    context: int = 2
    # Proprio width P (normalized outside the model); 0 = no proprio input.
    proprio_dim: int = 8
    # Action width A (normalized outside the model).
    action_dim: int = 4

    # -- per-frame encoder --
    # Channels of the 3-D conv stem (kernel 3 x 4 x 4, stride 1 x 4 x 4); the two 3 x 3 stride-2 convs
    # after it have 2x and 4x as many. The last map (S / 16 per side) is flattened into the frame token.
    channels: int = 16

    # -- temporal transformer (bidirectional over the W frame tokens) --
    dim: int = 128
    depth: int = 2
    heads: int = 4
    mlp_ratio: float = 4.0
    dropout: float = 0.1
    # Hidden width of the action MLP on the token of step t.
    head_hidden: int = 256

    def __post_init__(self) -> None:
        for name in ("image_size", "num_views", "action_dim", "channels", "dim", "depth", "heads", "head_hidden"):
            if getattr(self, name) <= 0:
                raise ValueError(f"InverseDynamicsConfig.{name} must be > 0, got {getattr(self, name)}")
        if self.context < 1:
            raise ValueError(f"InverseDynamicsConfig.context must be >= 1 (frames after t), got {self.context}")
        if self.proprio_dim < 0:
            raise ValueError(f"InverseDynamicsConfig.proprio_dim must be >= 0, got {self.proprio_dim}")
        if self.image_size % 16:
            raise ValueError(f"image_size {self.image_size} must be a multiple of 16 (the encoder's stride)")
        if self.channels % 8:
            raise ValueError(f"channels {self.channels} must be a multiple of 8 (GroupNorm with 8 groups)")
        if self.dim % self.heads:
            raise ValueError(f"dim {self.dim} is not divisible by heads {self.heads}")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout}")

    @property
    def window(self) -> int:
        """W, the frames whose tokens the transformer sees."""
        return 2 * self.context + 1

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> InverseDynamicsConfig:
        return dataclass_from_dict(cls, d)


# "small": the CPU default (the dataclass defaults); "tiny": the end-to-end tests.
IDM_PRESETS: dict[str, dict[str, Any]] = {
    "small": {},
    "tiny": {"channels": 8, "dim": 32, "depth": 1, "heads": 2, "head_hidden": 64, "dropout": 0.0},
}


def idm_config_from_preset(name: str, **overrides: Any) -> InverseDynamicsConfig:
    if name not in IDM_PRESETS:
        raise ValueError(f"unknown inverse dynamics preset {name!r}; presets: {sorted(IDM_PRESETS)}")
    return InverseDynamicsConfig.from_dict({**IDM_PRESETS[name], **overrides})
