"""VPT (Baker et al. 2022; paper section 4.1): an inverse dynamics model pseudo-labels the action-free
videos, then BC (the same network and budget as `bc`) trains on labeled + pseudo-labeled episodes."""

from anytraj.policies.common.configuration_track_policy import PRESETS
from anytraj.policies.factory import register_policy
from anytraj.policies.upstream import UpstreamStage, register_upstream
from anytraj.policies.vpt import idm
from anytraj.policies.vpt.configuration_vpt import InverseDynamicsConfig, VPTPolicyConfig
from anytraj.policies.vpt.health import vpt_health
from anytraj.policies.vpt.modeling_vpt import InverseDynamicsModel
from anytraj.policies.vpt.policy import UPSTREAM_KIND, VPTPolicy

register_policy(
    "vpt",
    VPTPolicy,
    presets=PRESETS,
    fixed={"bc_mode": True},
    description="VPT: BC on labeled + IDM-pseudo-labeled videos (the same network and budget as BC)",
    health=vpt_health,
)
register_upstream(
    UpstreamStage(
        kind=UPSTREAM_KIND,
        description="VPT's inverse dynamics model: trained on the labeled episodes, pseudo-labels the action-free "
        "training videos (non-causal: frames on both sides of t, every view, proprio)",
        config=idm.stage_config,
        run=idm.run_stage,
        checkpoint=idm.stage_checkpoint,
    )
)

__all__ = ["InverseDynamicsConfig", "InverseDynamicsModel", "VPTPolicy", "VPTPolicyConfig"]
