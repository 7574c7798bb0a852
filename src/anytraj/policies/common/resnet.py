"""ResNet-18's convolutional trunk (He et al. 2016) with GroupNorm, written here: torchvision cannot be used
with this torch (DESIGN.md section 9). R3M's encoder and Diffusion Policy's vision encoder are built on it;
they differ in the GroupNorm groups (R3M here: 4 everywhere; Chi et al.: channels // 16).

    stem     7 x 7 conv stride 2 + GroupNorm + ReLU + 3 x 3 max-pool stride 2     (N, w, S/4, S/4)
    stages   four stages of two BasicBlocks at w, 2w, 4w, 8w channels, stages 2-4 starting with stride 2
                                                                                   (N, 8w, S/32, S/32)

GroupNorm rather than BatchNorm: a sample's output never depends on the rest of its batch, and there are no
running statistics for an EMA of the weights to disagree with.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as F  # noqa: N812 (the PyTorch idiom)
from torch import nn

# channels -> GroupNorm groups
Groups = Callable[[int], int]


class BasicBlock(nn.Module):
    """ResNet's two-conv residual block: relu(x' + GN(conv(relu(GN(conv_s(x)))))), x' = x or its 1 x 1 projection."""

    def __init__(self, c_in: int, c_out: int, stride: int, groups: Groups) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1, bias=False)
        self.norm1 = nn.GroupNorm(groups(c_out), c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, padding=1, bias=False)
        self.norm2 = nn.GroupNorm(groups(c_out), c_out)
        self.shortcut = nn.Identity()
        if stride != 1 or c_in != c_out:
            self.shortcut = nn.Sequential(
                nn.Conv2d(c_in, c_out, 1, stride=stride, bias=False), nn.GroupNorm(groups(c_out), c_out)
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.norm1(self.conv1(x)))
        y = self.norm2(self.conv2(y))
        return F.relu(y + self.shortcut(x))


class ResNetTrunk(nn.Module):
    """ResNet-18's layout at base width `width`: (N, 3, S, S) normalized -> (N, 8 * width, S/32, S/32)."""

    def __init__(self, width: int, groups: Groups) -> None:
        super().__init__()
        w = width
        self.stem = nn.Sequential(
            nn.Conv2d(3, w, 7, stride=2, padding=3, bias=False),
            nn.GroupNorm(groups(w), w),
            nn.ReLU(),
            nn.MaxPool2d(3, stride=2, padding=1),
        )  # (N, w, S/4, S/4)
        stages, c_in = [], w
        for c_out, stride in ((w, 1), (2 * w, 2), (4 * w, 2), (8 * w, 2)):
            stages.append(nn.Sequential(BasicBlock(c_in, c_out, stride, groups), BasicBlock(c_out, c_out, 1, groups)))
            c_in = c_out
        self.stages = nn.Sequential(*stages)
        self.out_channels = 8 * w

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.stages(self.stem(x))  # (N, 8w, S/32, S/32)
