"""Diffusion Policy (Chi et al. 2023) and ATM Diffusion Policy (paper section 4.4): the same conditional
1-D U-Net policy on Chi et al.'s ResNet-18-GN encoder, without and with the frozen track transformer's tracks."""

from anytraj.policies.bench_hooks import register_latency_bench
from anytraj.policies.dp.bench import bench_diffusion
from anytraj.policies.dp.configuration_dp import PRESETS, DiffusionPolicyConfig
from anytraj.policies.dp.health import dp_health
from anytraj.policies.dp.policy import DiffusionPolicy
from anytraj.policies.factory import register_policy

# Chi et al.'s optimizer: AdamW lr 1e-4, betas (0.95, 0.999), weight decay 1e-6, 500 linear warm-up steps,
# then the cosine (the budget, in epochs, is the caller's).
DP_TRAINING = {"lr": 1e-4, "betas": (0.95, 0.999), "weight_decay": 1e-6, "warmup_steps": 500}

register_policy(
    "dp",
    DiffusionPolicy,
    model_type="diffusion_policy",
    presets=PRESETS,
    fixed={"bc_mode": True},
    description="Diffusion Policy: a ResNet-18-GN encoder, a conditional 1-D U-Net denoising 16-action chunks",
    health=dp_health,
    training=DP_TRAINING,
)
register_policy(
    "atm_dp",
    DiffusionPolicy,
    model_type="diffusion_policy",
    presets=PRESETS,
    fixed={"bc_mode": False},
    description="ATM-DP: Diffusion Policy conditioned on the frozen track transformer's tracks",
    health=dp_health,
    training=DP_TRAINING,
)
register_latency_bench("diffusion", bench_diffusion)

__all__ = ["DiffusionPolicy", "DiffusionPolicyConfig"]
