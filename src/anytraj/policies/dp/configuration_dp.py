"""Configuration of Diffusion Policy (Chi et al. 2023) and ATM Diffusion Policy (paper section 4.4).

The observation encoder is the BC policy's spatial encoder (the `TrackPolicyConfig` fields this class
inherits, at the same presets), so that DP against BC changes the policy class only, and ATM-DP
against DP adds only the predicted tracks. What replaces BC's temporal decoder and action head is
Chi et al.'s CNN variant: a conditional 1-D temporal U-Net denoising a chunk of `pred_horizon`
actions, conditioned (FiLM) on the diffusion step and the encodings of the last `frame_history`
frames (the observation horizon, 2).

The defaults follow Chi et al.'s CNN-based policy: prediction horizon 16, 8 actions executed per
inference, kernel 5, GroupNorm with 8 groups, 100 DDPM training steps with the squared-cosine
schedule, epsilon prediction, EMA with power 0.75. The U-Net widths are the presets' (Chi et al.:
256 / 512 / 1024; `small`: 64 / 128 / 256, for this 2-core CPU).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

from anytraj.config_io import dataclass_from_dict
from anytraj.policies.atm.configuration_atm import PRESETS as TRACK_POLICY_PRESETS
from anytraj.policies.atm.configuration_atm import TrackPolicyConfig


@dataclass
class DiffusionPolicyConfig(TrackPolicyConfig):
    """`TrackPolicyConfig` (the observation encoder: views, widths, tracks, bc_mode) + the diffusion head."""

    # -- the action chunk --
    # Actions predicted per inference, starting with the current step's.
    pred_horizon: int = 16
    # Of those, how many are executed before the next inference (open loop in between).
    action_steps: int = 8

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
        for name in ("pred_horizon", "action_steps", "unet_width", "unet_levels", "kernel_size", "norm_groups",
                     "step_embed_dim", "train_timesteps", "inference_steps"):  # fmt: skip
            if getattr(self, name) <= 0:
                raise ValueError(f"DiffusionPolicyConfig.{name} must be > 0, got {getattr(self, name)}")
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


# The encoder presets are BC's (same widths), with Chi et al.'s observation horizon of 2 frames.
PRESETS: dict[str, dict[str, Any]] = {
    "paper": {**TRACK_POLICY_PRESETS["paper"], "frame_history": 2},
    "small": {**TRACK_POLICY_PRESETS["small"], "frame_history": 2, "unet_width": 64, "step_embed_dim": 64},
    # the tests': the tiny encoder under small's U-Net (at width 16 or 32 it does not overfit 4 samples in 150 steps)
    "tiny": {**TRACK_POLICY_PRESETS["tiny"], "frame_history": 2, "unet_width": 64, "step_embed_dim": 64},
}
