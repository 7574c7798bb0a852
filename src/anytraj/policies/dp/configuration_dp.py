"""Configuration of Diffusion Policy (Chi et al. 2023) and ATM Diffusion Policy (paper section 4.4).

The observation encoder is Chi et al.'s (`vision_encoder="resnet18_gn"`, every preset): one ResNet-18
with GroupNorm and a spatial softmax per view (resnet_gn.py), each frame's view features and proprio
joined by the instruction embedding (the task, in a multi-task suite) and, for ATM-DP, the newest
frame's predicted tracks, so that ATM-DP against DP adds only the tracks. `"track_policy"` is the
encoder of the first mw10 entries: BC's ViT spatial encoder (the `TrackPolicyConfig` fields this
class inherits), which left DP worse than the constant mean action on held-out data. What replaces
BC's temporal decoder and action head is Chi et al.'s CNN variant: a conditional 1-D temporal U-Net
denoising a chunk of `pred_horizon` actions, conditioned (FiLM) on the diffusion step and that
condition over the last `frame_history` frames (the observation horizon, 2).

The defaults follow Chi et al.'s CNN-based policy: prediction horizon 16, 8 actions executed per
inference, kernel 5, GroupNorm with 8 groups, 100 DDPM training steps with the squared-cosine
schedule, epsilon prediction, EMA with power 0.75. The U-Net widths are the presets' (Chi et al.:
256 / 512 / 1024; `small`: 64 / 128 / 256, for this 2-core CPU).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

from anytraj.config_io import dataclass_from_dict
from anytraj.policies.common.configuration_track_policy import PRESETS as TRACK_POLICY_PRESETS
from anytraj.policies.common.configuration_track_policy import TrackPolicyConfig

VISION_ENCODERS = ("resnet18_gn", "track_policy")
# The small preset's ResNet width. Measured here (AVX2 CPU, 2 cores, fp32, forward + backward of 64 images at
# 128 px): width 16 trains 175 images/s, 32: 91, 64 (ResNet-18's): 23; a sample is 2 frames x the views, so
# width 16 keeps Diffusion Policy's step near BC's.
SMALL_RESNET_WIDTH = 16


@dataclass
class DiffusionPolicyConfig(TrackPolicyConfig):
    """`TrackPolicyConfig` (the observation encoder: views, widths, tracks, bc_mode) + the diffusion head."""

    # -- the action chunk --
    # Actions predicted per inference, starting with the current step's.
    pred_horizon: int = 16
    # Of those, how many are executed before the next inference (open loop in between).
    action_steps: int = 8

    # -- the observation encoder --
    # "resnet18_gn" (Chi et al.'s; resnet_gn.py) or "track_policy" (BC's / ATM's ViT spatial encoder, the
    # inherited fields). The default is the older one, so that a checkpoint whose config predates the field loads.
    vision_encoder: Literal["resnet18_gn", "track_policy"] = "track_policy"
    # Channels of the ResNet's first stage (ResNet-18: 64; the stages have 1, 2, 4, 8 x this).
    resnet_width: int = 64
    # Keypoint maps of the spatial softmax (robomimic: 32), and the Linear after it (robomimic: 64).
    resnet_keypoints: int = 32
    resnet_feature_dim: int = 64

    # -- the conditional 1-D U-Net --
    # Channels of the first level; each further level doubles them (3 levels: w, 2w, 4w).
    unet_width: int = 256
    # Levels of the U-Net; the chunk is halved between levels (pred_horizon must divide by 2^(levels-1)).
    unet_levels: int = 3
    # Temporal kernel of every Conv1d.
    kernel_size: int = 5
    # Groups of every GroupNorm (each level's channels must divide by it).
    norm_groups: int = 8
    # Width of the sinusoidal diffusion-step embedding (then an MLP of 4x that width back to it).
    step_embed_dim: int = 256

    # -- diffusion --
    # DDPM steps of the training noise schedule, and its beta schedule (diffusers' names).
    train_timesteps: int = 100
    beta_schedule: Literal["squaredcos_cap_v2", "linear", "scaled_linear"] = "squaredcos_cap_v2"
    # DDIM steps per inference (deterministic, eta = 0).
    inference_steps: int = 10
    # The initial noise of each episode's first inference comes from a generator seeded with this and
    # reseeded at every `reset`: an episode's actions do not depend on which process ran it.
    sample_seed: int = 0

    # -- EMA of the weights (inference uses the averaged copy) --
    use_ema: bool = True
    # decay = 1 - (1 + step / inv_gamma)^-power, clipped to [0, ema_max_decay] (diffusers' EMAModel).
    ema_power: float = 0.75
    ema_inv_gamma: float = 1.0
    ema_max_decay: float = 0.9999

    def __post_init__(self) -> None:
        super().__post_init__()
        for name in (
            "pred_horizon",
            "action_steps",
            "unet_width",
            "unet_levels",
            "kernel_size",
            "norm_groups",
            "step_embed_dim",
            "train_timesteps",
            "inference_steps",
            "resnet_width",
            "resnet_keypoints",
            "resnet_feature_dim",
        ):
            if getattr(self, name) <= 0:
                raise ValueError(f"DiffusionPolicyConfig.{name} must be > 0, got {getattr(self, name)}")
        if self.vision_encoder not in VISION_ENCODERS:
            raise ValueError(
                f"DiffusionPolicyConfig.vision_encoder must be one of {VISION_ENCODERS}, got {self.vision_encoder!r}"
            )
        if self.action_steps > self.pred_horizon:
            raise ValueError(f"action_steps {self.action_steps} exceeds pred_horizon {self.pred_horizon}")
        if self.pred_horizon % 2 ** (self.unet_levels - 1):
            raise ValueError(
                f"pred_horizon {self.pred_horizon} must be divisible by 2^(unet_levels - 1) = "
                f"{2 ** (self.unet_levels - 1)} (the U-Net halves the chunk between levels)"
            )
        if self.unet_width % self.norm_groups:
            raise ValueError(f"unet_width {self.unet_width} must be a multiple of norm_groups {self.norm_groups}")
        if self.kernel_size % 2 == 0:
            raise ValueError(f"kernel_size {self.kernel_size} must be odd (same-length convolutions)")
        if self.inference_steps > self.train_timesteps:
            raise ValueError(f"inference_steps {self.inference_steps} exceeds train_timesteps {self.train_timesteps}")
        if not 0.0 <= self.ema_max_decay < 1.0 or self.ema_power <= 0 or self.ema_inv_gamma <= 0:
            raise ValueError("EMA: ema_max_decay must be in [0, 1), ema_power and ema_inv_gamma > 0")

    @property
    def resnet(self) -> bool:
        """Whether the observation encoder is Chi et al.'s ResNet (else BC's ViT)."""
        return self.vision_encoder == "resnet18_gn"

    @property
    def frame_dim(self) -> int:
        """Width of one frame's encoding: every view's ResNet features, or the ViT's temporal width."""
        return self.num_views * self.resnet_feature_dim if self.resnet else self.temporal_dim

    @property
    def unet_dims(self) -> list[int]:
        """Channels per level, e.g. [256, 512, 1024]."""
        return [self.unet_width * 2**i for i in range(self.unet_levels)]

    def encoder_config(self) -> TrackPolicyConfig:
        """The observation encoder's own config (the inherited fields)."""
        fields = {k: v for k, v in self.to_dict().items() if k in TrackPolicyConfig.__dataclass_fields__}
        return TrackPolicyConfig.from_dict(fields)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> DiffusionPolicyConfig:
        return dataclass_from_dict(cls, d)


# Chi et al.'s encoder and observation horizon of 2 frames; the inherited fields are BC's presets (the tracks'
# shapes, proprio). "paper": the full ResNet-18 and U-Net; "small" narrows both for this 2-core CPU.
_RESNET = {"vision_encoder": "resnet18_gn", "frame_history": 2}
_SMALL_UNET = {"unet_width": 64, "step_embed_dim": 64}
_TINY_RESNET = {"resnet_width": 8, "resnet_keypoints": 8, "resnet_feature_dim": 16}
PRESETS: dict[str, dict[str, Any]] = {
    "paper": {**TRACK_POLICY_PRESETS["paper"], **_RESNET},
    "small": {**TRACK_POLICY_PRESETS["small"], **_RESNET, "resnet_width": SMALL_RESNET_WIDTH, **_SMALL_UNET},
    # the tests': a narrow ResNet under small's U-Net (at width 16 or 32 it does not overfit 4 samples in 150 steps)
    "tiny": {**TRACK_POLICY_PRESETS["tiny"], **_RESNET, **_SMALL_UNET, **_TINY_RESNET},
}
