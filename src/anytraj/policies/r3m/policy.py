"""R3M-finetune (paper section 4.1): BC whose image encoder is the R3M-pre-trained ResNet, fine-tuned
end to end with the BC loss.

The network is BC's (`TrackPolicy` with `bc_mode`: tracks zeroed, the instruction as a token) with each
view's patch encoder replaced by `R3MImageTokens`: one ResNet trunk shared by the views (one
representation, as R3M's) and a 1 x 1 projection to the spatial width per view. `build_training`
copies the pre-trained trunk (upstream kind "r3m_encoder") in; training, runtime and checkpoints are BC's. The trained policy holds its own copy of the
weights: loading it never reads the upstream checkpoint.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from torch import nn

from anytraj.policies.atm.policy import ATMPolicy
from anytraj.policies.base import PolicyNeeds, TrainingData
from anytraj.policies.r3m.configuration_r3m import R3MPolicyConfig
from anytraj.policies.r3m.modeling_r3m import R3MImageTokens, ResNetEncoder
from anytraj.policies.r3m.pretrain import load_r3m
from anytraj.policies.upstream import require_upstream

UPSTREAM_KIND = "r3m_encoder"


class R3MPolicy(ATMPolicy):
    """BC with the R3M encoder per view (see the module docstring)."""

    config_class = R3MPolicyConfig

    def __init__(self, config: R3MPolicyConfig) -> None:
        super().__init__(config)
        c = config
        self.trunk = ResNetEncoder(c.encoder_width)  # one representation for every view, as R3M's
        self.image_encoders = nn.ModuleList([R3MImageTokens(self.trunk, c.spatial_dim) for _ in range(c.num_views)])

    @classmethod
    def needs(cls, config: R3MPolicyConfig) -> PolicyNeeds:
        return PolicyNeeds(upstream=(UPSTREAM_KIND,), frame_history=config.frame_history, text=True)

    @classmethod
    def build_training(
        cls, make_config: Callable[..., R3MPolicyConfig], data: TrainingData, upstream: dict[str, Path]
    ) -> tuple[R3MPolicy, torch.utils.data.Dataset, dict[str, Any]]:
        source = require_upstream(upstream, UPSTREAM_KIND, "r3m")
        pretrained, meta = load_r3m(source)
        width, size = pretrained.config.width, pretrained.config.image_size
        if size != data.image_size or meta["dataset"]["views"] != data.views:
            raise ValueError(
                f"R3M encoder {source} was pre-trained on {size} px views {meta['dataset']['views']}, "
                f"the policy reads {data.image_size} px views {data.views}"
            )

        def make(**derived: Any) -> R3MPolicyConfig:
            config = make_config(**derived, encoder_width=width)
            if config.encoder_width != width:
                raise ValueError(f"encoder_width {config.encoder_width} differs from the pre-trained encoder's {width}")
            return config

        policy, train_set, extra = super().build_training(make, data, upstream)
        policy.trunk.load_state_dict(pretrained.encoder.state_dict())
        extra |= {
            "r3m_encoder_source": str(source),
            "r3m_pretraining": meta.get("pretraining"),
            "r3m_encoder_steps": (meta.get("training") or {}).get("step"),
        }
        return policy, train_set, extra
