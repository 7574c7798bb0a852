"""Chi et al.'s vision encoder for Diffusion Policy: a ResNet-18 with GroupNorm and a spatial softmax.

The trunk is ResNet-18's (He et al. 2016) at base width `width` (policies/common/resnet.py: torchvision
cannot be used with this torch). As Chi et al. do (their `replace_bn_with_gn`), every BatchNorm is a
GroupNorm with channels // 16 groups, since BatchNorm's running statistics interact badly with the EMA
of the weights. The global average pool is replaced by robomimic's spatial softmax: a 1x1
convolution to `keypoints` maps, a softmax over each map's positions (learned temperature), and each
map's expected (x, y) in [-1, 1]; then a Linear to `feature_dim`. One encoder per camera view (Chi et
al. do not share them).

N = images, S = image side, C = 8 * width channels of the last stage, s = S / 32 its side.

    image (N, 3, S, S) in [0, 1] -> normalized -> ResNet-18-GN trunk    (N, C, s, s)
    spatial softmax                                                       (N, keypoints * 2)
    Linear                                                                (N, feature_dim)
"""

from __future__ import annotations

import torch
from torch import nn

from anytraj.policies.common.resnet import ResNetTrunk


def chi_groups(channels: int) -> int:
    """Chi et al.'s replacement of BatchNorm: channels // 16 groups (at least one)."""
    return max(1, channels // 16)


class SpatialSoftmax(nn.Module):
    """(N, C, h, w) feature maps -> (N, keypoints * 2) expected (x, y) of each keypoint map, in [-1, 1]."""

    def __init__(self, channels: int, keypoints: int) -> None:
        super().__init__()
        self.to_keypoints = nn.Conv2d(channels, keypoints, 1)
        self.log_temperature = nn.Parameter(torch.zeros(()))  # robomimic: learnable, starts at 1

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        maps = self.to_keypoints(x)  # (N, K, h, w)
        h, w = maps.shape[-2:]
        ys = torch.linspace(-1.0, 1.0, h, dtype=maps.dtype, device=maps.device)
        xs = torch.linspace(-1.0, 1.0, w, dtype=maps.dtype, device=maps.device)
        grid_y, grid_x = torch.meshgrid(ys, xs, indexing="ij")  # (h, w) each
        attention = torch.softmax(maps.flatten(2) / self.log_temperature.exp(), dim=-1)  # (N, K, h*w)
        expected_x = (attention * grid_x.flatten()).sum(-1)  # (N, K)
        expected_y = (attention * grid_y.flatten()).sum(-1)  # (N, K)
        return torch.stack([expected_x, expected_y], dim=-1).flatten(1)  # (N, K*2)


class ResNet18GN(nn.Module):
    """One camera view's encoder (see the module docstring)."""

    def __init__(self, width: int = 64, keypoints: int = 32, feature_dim: int = 64) -> None:
        super().__init__()
        self.trunk = ResNetTrunk(width, chi_groups)
        self.pool = SpatialSoftmax(self.trunk.out_channels, keypoints)
        self.out = nn.Linear(keypoints * 2, feature_dim)
        self.register_buffer("pixel_mean", torch.tensor([0.5, 0.5, 0.5]).view(1, 3, 1, 1))  # no pre-trained
        self.register_buffer("pixel_std", torch.tensor([0.5, 0.5, 0.5]).view(1, 3, 1, 1))  # statistics to match
        for m in self.modules():  # torchvision's ResNet initialization
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """(N, 3, S, S) in [0, 1] -> (N, feature_dim)."""
        x = (images - self.pixel_mean) / self.pixel_std
        return self.out(self.pool(self.trunk(x)))
