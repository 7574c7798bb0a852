"""Diffusion Policy (Chi et al. 2023) and ATM Diffusion Policy (paper section 4.4): the same conditional
1-D U-Net policy on BC's observation encoder, without and with the frozen track transformer's tracks."""

from anytraj.policies.dp.configuration_dp import PRESETS, DiffusionPolicyConfig
from anytraj.policies.dp.health import dp_health
from anytraj.policies.dp.policy import DiffusionPolicy
from anytraj.policies.factory import register_policy

register_policy("dp", DiffusionPolicy, model_type="diffusion_policy", presets=PRESETS, fixed={"bc_mode": True},
                description="Diffusion Policy: BC's encoder, a conditional 1-D U-Net denoising 16-action chunks",
                health=dp_health)  # fmt: skip
register_policy("atm_dp", DiffusionPolicy, model_type="diffusion_policy", presets=PRESETS, fixed={"bc_mode": False},
                description="ATM-DP: Diffusion Policy conditioned on the frozen track transformer's tracks",
                health=dp_health)  # fmt: skip

__all__ = ["DiffusionPolicy", "DiffusionPolicyConfig"]
