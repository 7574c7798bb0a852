"""The conditional 1-D temporal U-Net of Diffusion Policy (Chi et al. 2023, its CNN variant).

Written here because diffusers has no 1-D U-Net conditioned on a global vector. B = batch, H = the
chunk's timesteps, A = action width, C = channels of a level, G = the global condition's width.

    step embedding   sinusoidal(step) -> Linear -> Mish -> Linear            (B, E)
    condition        [step embedding, observation encoding]                 (B, E + G)
    down levels      2 residual blocks, then a stride-2 Conv1d (not after the last level)
    middle           2 residual blocks at the widest level
    up levels        skip concatenated, 2 residual blocks, then a stride-2 ConvTranspose1d
    output           Conv1d block, then a 1 x 1 Conv1d back to A channels

A residual block is Conv1d - GroupNorm - Mish twice, with FiLM between them: a Linear of the
condition gives a per-channel scale and bias for the first block's output.
"""

from __future__ import annotations

import itertools
import math

import torch
from torch import nn


class SinusoidalStepEmbedding(nn.Module):
    """(B,) diffusion steps -> (B, dim): sin and cos at geometric frequencies (the transformer's)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.dim = dim

    def forward(self, steps: torch.Tensor) -> torch.Tensor:
        half = self.dim // 2
        freqs = torch.exp(-math.log(10_000) * torch.arange(half, device=steps.device) / max(half - 1, 1))
        angles = steps.float()[:, None] * freqs[None]  # (B, half)
        return torch.cat([angles.sin(), angles.cos()], dim=-1)  # (B, 2 * half)


class ConvBlock(nn.Module):
    """Conv1d (same length) -> GroupNorm -> Mish: (B, C_in, H) -> (B, C_out, H)."""

    def __init__(self, c_in: int, c_out: int, kernel: int, groups: int) -> None:
        super().__init__()
        self.block = nn.Sequential(
            nn.Conv1d(c_in, c_out, kernel, padding=kernel // 2), nn.GroupNorm(groups, c_out), nn.Mish()
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.block(x)


class ResidualBlock(nn.Module):
    """Two ConvBlocks with FiLM from the condition between them, and a residual connection."""

    def __init__(self, c_in: int, c_out: int, cond_dim: int, kernel: int, groups: int) -> None:
        super().__init__()
        self.first = ConvBlock(c_in, c_out, kernel, groups)
        self.second = ConvBlock(c_out, c_out, kernel, groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * c_out))  # (B, G') -> (B, 2 * C_out)
        self.skip = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        y = self.first(x)  # (B, C_out, H)
        scale, bias = self.film(cond).unsqueeze(-1).chunk(2, dim=1)  # 2 x (B, C_out, 1)
        y = self.second(scale * y + bias)
        return y + self.skip(x)


class ConditionalUnet1D(nn.Module):
    """(B, H, A) noisy actions, (B,) diffusion steps, (B, G) condition -> (B, H, A) predicted noise."""

    def __init__(
        self, action_dim: int, cond_dim: int, dims: list[int], step_embed_dim: int, kernel: int, groups: int
    ) -> None:
        super().__init__()
        E = step_embed_dim
        self.step_embedding = nn.Sequential(
            SinusoidalStepEmbedding(E), nn.Linear(E, 4 * E), nn.Mish(), nn.Linear(4 * E, E)
        )
        cond = E + cond_dim
        widths = [action_dim, *dims]
        self.down = nn.ModuleList()
        for i, (c_in, c_out) in enumerate(itertools.pairwise(widths)):
            last = i == len(dims) - 1
            self.down.append(
                nn.ModuleList(
                    [
                        ResidualBlock(c_in, c_out, cond, kernel, groups),
                        ResidualBlock(c_out, c_out, cond, kernel, groups),
                        nn.Conv1d(c_out, c_out, 3, stride=2, padding=1) if not last else nn.Identity(),
                    ]
                )
            )
        self.middle = nn.ModuleList([ResidualBlock(dims[-1], dims[-1], cond, kernel, groups) for _ in range(2)])
        self.up = nn.ModuleList()
        # One up level per down level but the first, each doubling the length again; the first down
        # level's output is not used as a skip (as in Chi et al.'s network).
        for c_out, c_in in reversed(list(itertools.pairwise(dims))):
            self.up.append(
                nn.ModuleList(
                    [
                        ResidualBlock(2 * c_in, c_out, cond, kernel, groups),
                        ResidualBlock(c_out, c_out, cond, kernel, groups),
                        nn.ConvTranspose1d(c_out, c_out, 4, stride=2, padding=1),
                    ]
                )
            )
        self.out = nn.Sequential(ConvBlock(dims[0], dims[0], kernel, groups), nn.Conv1d(dims[0], action_dim, 1))

    def forward(self, sample: torch.Tensor, steps: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        x = sample.transpose(1, 2)  # (B, A, H)
        c = torch.cat([self.step_embedding(steps), cond], dim=-1)  # (B, E + G)
        skips = []
        for first, second, downsample in self.down:
            x = second(first(x, c), c)
            skips.append(x)
            x = downsample(x)  # (B, C, H / 2) except after the last level
        for block in self.middle:
            x = block(x, c)
        for first, second, upsample in self.up:
            x = torch.cat([x, skips.pop()], dim=1)  # (B, 2C, H') the matching down level's output
            x = upsample(second(first(x, c), c))
        return self.out(x).transpose(1, 2)  # (B, H, A)
