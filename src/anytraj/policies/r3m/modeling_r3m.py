"""R3M (Nair et al. 2023): a ResNet-18-style image encoder, its pre-training objective, and the encoder
as a policy's image tokenizer.

B = batch of videos, E = embedding width (8 * base width), D = instruction width, S = image side.

    ResNetEncoder (ResNet-18's layout: a 7 x 7 stride-2 stem + 3 x 3 max-pool, then four stages of two
    BasicBlocks at width w, 2w, 4w, 8w, the last three starting with stride 2; GroupNorm (4 groups) instead of
    BatchNorm so that a sample's output never depends on the rest of its batch)
      (N, 3, S, S) normalized -> feature map (N, 8w, S/32, S/32) -> global average = embedding (N, E)

    R3M objective, on batch["frames"] (B, 4, 3, S, S) = [first frame, s0, s1, s2] of one video each, s0 < s1 < s2:
      similarity     sim(a, b) = -||a - b||_2
      time-contrastive InfoNCE, twice per video: anchor s0, positive s1 (closer in time), negatives s2 and
        the s0 frames of the other videos; anchor s2, positive s1, negatives s0 and the other videos' s2
      video-language alignment InfoNCE: an MLP scores (e_first, e_t, instruction); positive (first, s2,
        own instruction) - progress along the video - against (first, s0), (first, s1) of the same video
        and (first_j, s2_j) of every other video j whose instruction differs (same-task videos are no negatives)
      + l1_weight * mean ||e||_1 + l2_weight * mean ||e||_2 over every embedding of the batch

    R3MImageTokens: the encoder's last map as a policy's image tokens (N, (S/32)^2, Ds) (a 1 x 1 conv to Ds);
    the views of a policy share one trunk and each has its own projection.
"""

from __future__ import annotations

import torch
from torch import nn

from anytraj.policies.common.modeling_track_policy import IMAGENET_MEAN, IMAGENET_STD
from anytraj.policies.common.resnet import ResNetTrunk
from anytraj.policies.r3m.configuration_r3m import R3MConfig

GROUPS = 4  # GroupNorm groups (at the narrowest stage of the default width 8: two channels per group)


class ResNetEncoder(ResNetTrunk):
    """ResNet-18's layout at base width `width` (policies/common/resnet.py), GroupNorm with 4 groups:
    (N, 3, S, S) normalized -> (N, 8 * width, S/32, S/32)."""

    def __init__(self, width: int) -> None:
        super().__init__(width, groups=lambda channels: GROUPS)

    def embed(self, x: torch.Tensor) -> torch.Tensor:
        """(N, 3, S, S) normalized -> (N, 8w) the R3M embedding (global average of the last map)."""
        return self(x).mean(dim=(2, 3))


def neg_distance(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """R3M's similarity -||a - b||_2 over the last dim, broadcasting (a tiny epsilon keeps the gradient finite at 0)."""
    return -((a - b).pow(2).sum(-1) + 1e-8).sqrt()


def info_nce(logits: torch.Tensor) -> torch.Tensor:
    """(B, 1 + negatives) logits, the positive first (-inf = no such negative) -> mean -log softmax[0]."""
    return (torch.logsumexp(logits, dim=1) - logits[:, 0]).mean()


class R3MModel(nn.Module):
    """The R3M pre-training model: see the module docstring."""

    def __init__(self, config: R3MConfig) -> None:
        super().__init__()
        self.config = c = config
        self.register_buffer("pixel_mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("pixel_std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        self.encoder = ResNetEncoder(c.width)
        E = c.embed_dim
        # The scorer MLP([e_first, e_t, instruction]) with its first layer split by input: the video part and
        # the language part add, so every (video j, instruction i) pair costs one addition.
        self.score_video = nn.Linear(2 * E, c.lang_hidden)
        self.score_text = nn.Linear(c.text_dim, c.lang_hidden, bias=False)
        self.score_out = nn.Sequential(
            nn.ReLU(), nn.Linear(c.lang_hidden, c.lang_hidden), nn.ReLU(), nn.Linear(c.lang_hidden, 1)
        )

    def embed(self, images: torch.Tensor) -> torch.Tensor:
        """(N, 3, S, S) float in [0, 1] -> (N, E)."""
        return self.encoder.embed((images - self.pixel_mean) / self.pixel_std)

    def score(
        self, first: torch.Tensor, frame: torch.Tensor, text: torch.Tensor, pairwise: bool = False
    ) -> torch.Tensor:
        """Alignment scores: first, frame (B, E), text (B, D) -> (B,) video i with instruction i, or with
        `pairwise` (B, B) instruction i with video j."""
        video = self.score_video(torch.cat([first, frame], dim=-1))  # (B, H)
        words = self.score_text(text)  # (B, H)
        hidden = words[:, None] + video[None] if pairwise else words + video  # (B, B, H) | (B, H)
        return self.score_out(hidden).squeeze(-1)

    def objective(self, z: torch.Tensor, text: torch.Tensor) -> dict[str, torch.Tensor]:
        """The R3M loss terms of embeddings z (B, 4, E) = [first, s0, s1, s2] per video and the videos'
        instruction embeddings text (B, D): {"tcn", "lang", "l1", "l2", "tcn_acc"} (unweighted)."""
        B = z.shape[0]
        first, s0, s1, s2 = z.unbind(1)  # 4 x (B, E)
        others = ~torch.eye(B, dtype=torch.bool, device=z.device)  # (B, B) True off the diagonal

        def tcn(anchor: torch.Tensor, positive: torch.Tensor, farther: torch.Tensor) -> torch.Tensor:
            across = neg_distance(anchor[:, None], anchor[None]).masked_fill(~others, float("-inf"))  # (B, B)
            logits = [neg_distance(anchor, positive)[:, None], neg_distance(anchor, farther)[:, None], across]
            return info_nce(torch.cat(logits, dim=1))  # (B, 2 + B)

        text = text.to(z.dtype)  # (B, D)
        same_text = (text[:, None] == text[None]).all(-1)  # (B, B) same instruction: no negative
        own = torch.stack([self.score(first, f, text) for f in (s2, s0, s1)], dim=1)  # (B, 3) positive first
        across = self.score(first, s2, text, pairwise=True).masked_fill(same_text, float("-inf"))  # (B, B)
        lang_logits = torch.cat([own, across], dim=1)  # (B, 3 + B)
        return {
            "tcn": (tcn(s0, s1, s2) + tcn(s2, s1, s0)) / 2,
            "lang": info_nce(lang_logits),
            "l1": z.abs().sum(-1).mean(),
            "l2": z.pow(2).sum(-1).sqrt().mean(),
            "tcn_acc": (neg_distance(s0, s1) > neg_distance(s0, s2)).float().mean(),
        }

    def forward(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        """batch: "frames" (B, 4, 3, S, S) in [0, 1] ([first, s0, s1, s2] of one video each), "text_emb" (B, D).
        Returns (the weighted R3M loss, metrics)."""
        c = self.config
        frames = batch["frames"]  # (B, 4, 3, S, S)
        if frames.ndim != 5 or frames.shape[1] != 4 or tuple(frames.shape[2:]) != (3, c.image_size, c.image_size):
            raise ValueError(f"frames must be (B, 4, 3, {c.image_size}, {c.image_size}), got {tuple(frames.shape)}")
        z = self.embed(frames.flatten(0, 1)).view(frames.shape[0], 4, -1)  # (B, 4, E)
        parts = self.objective(z, batch["text_emb"])
        loss = c.tcn_weight * parts["tcn"] + c.lang_weight * parts["lang"]
        loss = loss + c.l1_weight * parts["l1"] + c.l2_weight * parts["l2"]
        return loss, {"loss": loss.item(), **{k: v.item() for k, v in parts.items()}}


class R3MImageTokens(nn.Module):
    """One view's image encoder on a (possibly shared) R3M trunk: (N, 3, S, S) normalized -> (N, (S/32)^2, dim)."""

    def __init__(self, trunk: ResNetEncoder, dim: int) -> None:
        super().__init__()
        self.trunk = trunk
        self.proj = nn.Conv2d(trunk.out_channels, dim, kernel_size=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(self.trunk(x)).flatten(2).transpose(1, 2)  # (N, P, dim)
