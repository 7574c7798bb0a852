"""Configuration of UniPi and UniPi-Replan (Du et al. 2023, as implemented by Ko et al. 2023 "AVDC";
paper appendix "Discussions on the UniPi Baselines"; DESIGN.md section 8).

Two models:

- `VideoModelConfig`: the language-conditioned video diffusion model (the upstream stage). AVDC's
  recipe at this CPU's scale: diffusers' `UNet2DModel` over one condition frame and `num_frames`
  future frames, all stacked along the channels (input 3 + 3N channels: the condition frame
  concatenated channel-wise with the noisy frames; output 3N), the instruction embedding projected
  and added to the timestep embedding (`class_embed_type="identity"`), 100 DDPM steps with the
  cosine schedule, v-prediction with min-SNR weighting, an EMA of the weights, the text replaced by
  a learned null embedding 10 % of the time (classifier-free guidance), DDIM sampling.
  UniPi's model predicts 7 frames spaced evenly from the condition frame to the episode end
  (`frame_stride=None`); UniPi-Replan's predicts the one frame 8 steps ahead (`frame_stride=8`).

  Why the frames are stacked along the channels instead of predicted one at a time with their index
  as a condition: a 32 px UNet pass costs the same whatever the channel count of its first and last
  convolution, so one pass denoises a whole 7-frame plan; one frame per pass would cost 7x per
  training sample and 7x per plan. Measured here (fp32, the `small` preset, 1.1 M parameters):
  0.52 GFLOP per pass at 32 px; at 64 px with one more level it is ~4x that, too slow to train on two
  cores in a benchmark's budget, so the model works at 32 px (frames area-downsampled from the
  dataset's) and the policy upsamples its goal image.

- `UniPiPolicyConfig`: the goal-conditioned policy pi(a_t, done | o_t, goal). BC's network (every
  `TrackPolicyConfig` field, the same presets) with the goal image as one more view: its own patch
  encoder and view embedding, the goal upsampled to the policy's image size inside the network; no
  tracks and no instruction token (the goal carries the task, as in UniPi); the action head
  predicts the action and the done flag. MSE on both.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Literal

from anytraj.config_io import dataclass_from_dict
from anytraj.policies.common.configuration_track_policy import PRESETS as TRACK_POLICY_PRESETS
from anytraj.policies.common.configuration_track_policy import TrackPolicyConfig


@dataclass
class VideoModelConfig:
    """The video diffusion model: UNet, conditioning, what it predicts, diffusion and EMA."""

    # -- what it predicts --
    # Side of the square frames the model works at (frames are area-downsampled to it); 32 px here.
    image_size: int = 32
    # The camera view it models (the third-person view).
    view: str = "agentview"
    # N, future frames predicted from one condition frame (UniPi: 7; UniPi-Replan: 1).
    num_frames: int = 7
    # None: the N frames are spaced evenly from the condition frame to the episode's last frame
    # (AVDC's `frameskip=None`: index k at floor(k * (T_left - 1) / N)). An int: frames every
    # `frame_stride` steps after the condition frame, the last frame repeated past the end (Replan: 8).
    frame_stride: int | None = None
    # Training clips start at a uniformly drawn frame (AVDC); False: always at frame 0.
    random_start: bool = True
    # Width of the instruction embedding (384 for all-MiniLM-L6-v2).
    text_dim: int = 384

    # -- the UNet (diffusers' UNet2DModel) --
    # Channels of the first level; level i has width * channel_mult[i]; the map halves between levels.
    width: int = 32
    channel_mult: list[int] = field(default_factory=lambda: [1, 2, 2])
    # ResNet blocks per level on the way down (diffusers' up blocks have one more).
    layers_per_block: int = 1
    # Self-attention at the lowest level (down and up) and in the middle block.
    attention: bool = True
    attention_head_dim: int = 32
    # GroupNorm groups (every level's width must divide by it).
    norm_groups: int = 8

    # -- diffusion --
    train_timesteps: int = 100
    beta_schedule: Literal["squaredcos_cap_v2", "linear", "scaled_linear"] = "squaredcos_cap_v2"
    # Min-SNR loss weighting (Hang et al. 2023; AVDC): weight min(SNR, gamma) / (SNR + 1) on the
    # v-prediction MSE. 0 = unweighted.
    min_snr_gamma: float = 5.0
    # Probability that a training sample's instruction is replaced by the learned null embedding.
    text_drop_prob: float = 0.1
    # DDIM steps per generation (eta 0, "trailing" spacing: the first step is at pure noise).
    sample_steps: int = 10
    # Classifier-free guidance: eps_uncond + scale * (eps_cond - eps_uncond); 1.0 = conditional only
    # (one UNet pass per step; any other value runs the null-text pass too).
    guidance_scale: float = 1.0

    # -- EMA of the weights (sampling uses the average) --
    # decay = 1 - (1 + step / inv_gamma)^-power, clipped to [0, ema_max_decay] (diffusers' EMAModel
    # with warm-up; AVDC's decay 0.999 is the cap).
    ema_power: float = 0.75
    ema_inv_gamma: float = 1.0
    ema_max_decay: float = 0.999
    # Keep the EMA copy inside the model (training). The stage exports the averaged weights as a
    # model without a copy (use_ema False): that is the checkpoint policies get.
    use_ema: bool = True

    def __post_init__(self) -> None:
        self.channel_mult = [int(m) for m in self.channel_mult]
        for name in (
            "image_size",
            "num_frames",
            "text_dim",
            "width",
            "layers_per_block",
            "attention_head_dim",
            "norm_groups",
            "train_timesteps",
            "sample_steps",
        ):
            if getattr(self, name) <= 0:
                raise ValueError(f"VideoModelConfig.{name} must be > 0, got {getattr(self, name)}")
        if not self.channel_mult or min(self.channel_mult) <= 0:
            raise ValueError(f"channel_mult must be a non-empty list of positive ints, got {self.channel_mult}")
        if self.image_size % 2 ** (len(self.channel_mult) - 1):
            raise ValueError(
                f"image_size {self.image_size} must be divisible by 2^(levels - 1) = "
                f"{2 ** (len(self.channel_mult) - 1)} (the UNet halves the map between levels)"
            )
        bad = [self.width * m for m in self.channel_mult if (self.width * m) % self.norm_groups]
        if bad:
            raise ValueError(f"level widths {bad} are not multiples of norm_groups {self.norm_groups}")
        lowest = self.width * self.channel_mult[-1]
        if self.attention and lowest % self.attention_head_dim:
            raise ValueError(
                f"the lowest level's width {lowest} is not a multiple of attention_head_dim "
                f"{self.attention_head_dim} (the heads would not cover its channels)"
            )
        if self.frame_stride is not None and self.frame_stride <= 0:
            raise ValueError(f"frame_stride must be > 0 or None, got {self.frame_stride}")
        if not 0.0 <= self.text_drop_prob < 1.0 or self.min_snr_gamma < 0 or self.guidance_scale < 0:
            raise ValueError("need 0 <= text_drop_prob < 1, min_snr_gamma >= 0 and guidance_scale >= 0")
        if self.sample_steps > self.train_timesteps:
            raise ValueError(f"sample_steps {self.sample_steps} exceeds train_timesteps {self.train_timesteps}")
        if not 0.0 <= self.ema_max_decay < 1.0 or self.ema_power <= 0 or self.ema_inv_gamma <= 0:
            raise ValueError("EMA: ema_max_decay must be in [0, 1), ema_power and ema_inv_gamma > 0")
        if not self.view:
            raise ValueError("VideoModelConfig.view must name a camera view")

    @property
    def block_out_channels(self) -> tuple[int, ...]:
        return tuple(self.width * m for m in self.channel_mult)

    @property
    def time_embed_dim(self) -> int:
        """Width of UNet2DModel's timestep embedding (4 x the first level), which the text embedding is added to."""
        return 4 * self.width

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> VideoModelConfig:
        return dataclass_from_dict(cls, d)


# "small": the benchmark's (1.1 M parameters, 0.52 GFLOP per pass at 32 px); "tiny": the tests.
VIDEO_MODEL_PRESETS: dict[str, dict[str, Any]] = {
    "small": {},
    "tiny": {"image_size": 16, "width": 8, "channel_mult": [1, 2], "attention_head_dim": 8, "sample_steps": 4},
}
# What the two kinds predict (UniPi: the plan; UniPi-Replan: the frame H = 8 steps ahead).
VIDEO_MODEL_KINDS: dict[str, dict[str, Any]] = {
    "plan": {"num_frames": 7, "frame_stride": None},
    "replan": {"num_frames": 1, "frame_stride": 8},
}


def video_model_config(preset: str = "small", kind: str = "plan", **overrides: Any) -> VideoModelConfig:
    if preset not in VIDEO_MODEL_PRESETS:
        raise ValueError(f"unknown video model preset {preset!r}; presets: {sorted(VIDEO_MODEL_PRESETS)}")
    if kind not in VIDEO_MODEL_KINDS:
        raise ValueError(f"unknown video model kind {kind!r}; kinds: {sorted(VIDEO_MODEL_KINDS)}")
    return VideoModelConfig.from_dict({**VIDEO_MODEL_PRESETS[preset], **VIDEO_MODEL_KINDS[kind], **overrides})


@dataclass
class UniPiPolicyConfig(TrackPolicyConfig):
    """BC's network fields (`TrackPolicyConfig`; `num_views` counts the observed views, the goal is one
    more) + the goal and how it is followed. The track fields are not read: UniPi's policy has no
    tracks (early_fusion, late_fusion and bc_mode must stay False) and no instruction token."""

    early_fusion: bool = False
    late_fusion: bool = False

    # -- the goal image --
    # Side of the goal frames (the video model's resolution; taken from it).
    goal_size: int = 32
    # The view the goal frames show (the video model's; it must be one of the policy's views).
    goal_view: str = "agentview"
    # Training goals: the frame d steps after t, d uniform in 1..t_max (paper: 16 for LIBERO-Object /
    # -Spatial, 50 for -Goal / -Long), or the next frame (d = 1) with probability next_frame_prob
    # (paper: 10 %, against the imbalance of the done flag); clamped to the episode's last frame.
    t_max: int = 16
    next_frame_prob: float = 0.1
    # Weight of the done flag's MSE next to the action MSE.
    done_weight: float = 1.0
    # The policy moves to the next sub-goal when its done output exceeds this.
    done_threshold: float = 0.5

    # -- how sub-goals are made at run time (fixed by the registered name) --
    # False (unipi): one plan of N frames from the first frame of the episode, followed open loop,
    # sub-goal i until done, then i + 1. True (unipi_replan): every replan_every steps, the video model
    # predicts the frame replan_every steps ahead of the current one, which becomes the goal.
    replan: bool = False
    # UniPi-Replan's H: the video model's frame stride (taken from it).
    replan_every: int = 8
    # The video model's initial noise comes from a generator reseeded with this at every `reset`.
    sample_seed: int = 0
    # DDIM steps per generation at run time. None: chosen when the policy is trained, the count with the
    # lowest generation error on held-out videos (video_model.choose_sample_steps); the chosen count is
    # what the checkpoint stores.
    sample_steps: int | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.early_fusion or self.late_fusion or self.bc_mode:
            raise ValueError(
                "UniPi's policy reads no tracks and no instruction token: early_fusion, late_fusion "
                "and bc_mode must be False"
            )
        if self.sample_steps is not None and self.sample_steps <= 0:
            raise ValueError(f"UniPiPolicyConfig.sample_steps must be > 0 or None, got {self.sample_steps}")
        for name in ("goal_size", "t_max", "replan_every"):
            if getattr(self, name) <= 0:
                raise ValueError(f"UniPiPolicyConfig.{name} must be > 0, got {getattr(self, name)}")
        if not 0.0 <= self.next_frame_prob <= 1.0 or self.done_weight < 0:
            raise ValueError("need 0 <= next_frame_prob <= 1 and done_weight >= 0")

    def network_config(self) -> TrackPolicyConfig:
        """The BC-family network inside: one more view (the goal), one more output (done)."""
        fields = {k: v for k, v in self.to_dict().items() if k in TrackPolicyConfig.__dataclass_fields__}
        return TrackPolicyConfig.from_dict(
            {**fields, "num_views": self.num_views + 1, "action_dim": self.action_dim + 1}
        )

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> UniPiPolicyConfig:
        return dataclass_from_dict(cls, d)


# BC's presets (same widths and frame history), so that UniPi against BC changes what the policy is given.
PRESETS: dict[str, dict[str, Any]] = {name: dict(fields) for name, fields in TRACK_POLICY_PRESETS.items()}
