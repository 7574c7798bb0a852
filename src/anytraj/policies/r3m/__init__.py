"""R3M-finetune (Nair et al. 2023; paper section 4.1): a ResNet-18-style encoder pre-trained in-domain
with the R3M objective on every training video, then BC with that encoder, fine-tuned end to end."""

from anytraj.policies.common.configuration_track_policy import PRESETS
from anytraj.policies.factory import register_policy
from anytraj.policies.r3m import pretrain
from anytraj.policies.r3m.configuration_r3m import R3MConfig, R3MPolicyConfig
from anytraj.policies.r3m.health import r3m_health
from anytraj.policies.r3m.modeling_r3m import R3MModel, ResNetEncoder
from anytraj.policies.r3m.policy import UPSTREAM_KIND, R3MPolicy
from anytraj.policies.upstream import UpstreamStage, register_upstream

register_policy(
    "r3m",
    R3MPolicy,
    presets=PRESETS,
    fixed={"bc_mode": True},
    description="R3M-finetune: BC with an R3M-pre-trained ResNet encoder (in-domain), fine-tuned",
    health=r3m_health,
)
register_upstream(
    UpstreamStage(
        kind=UPSTREAM_KIND,
        description="R3M's image encoder, pre-trained in-domain (no Ego4D weights offline) on every training video: "
        "time-contrastive InfoNCE, video-language alignment, L1 + L2 penalties",
        config=pretrain.stage_config,
        run=pretrain.run_stage,
        checkpoint=pretrain.stage_checkpoint,
    )
)

__all__ = ["R3MConfig", "R3MModel", "R3MPolicy", "R3MPolicyConfig", "ResNetEncoder"]
