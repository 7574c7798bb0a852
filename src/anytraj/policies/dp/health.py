"""Diffusion Policy's and ATM-DP's health: a denoised action must beat the constant mean action on held-out
frames, and come within reach of BC's (the same encoder with a regression head) at the same budget."""

from __future__ import annotations

from anytraj.policies.health import HealthCheck, HealthInputs, at_most, below

# "Within reach of BC": at most this multiple of BC's held-out action error (same seed). Chi et al. report
# Diffusion Policy at or above BC's success; a held-out error several times BC's means it is not yet trained.
BC_REACH = 1.5


def dp_health(inputs: HealthInputs) -> list[HealthCheck]:
    mine, mean, bc = inputs.offline_error(), inputs.mean_action_error(), inputs.offline_error("bc")
    return [
        below(
            "held-out action error below the constant mean action's",
            mine,
            mean,
            "first action of the chunk denoised at every held-out frame vs the stored action; the bar always "
            "predicts the training mean action (normalized units, the same frames)",
        ),
        at_most(
            f"held-out action error within {BC_REACH}x BC's (same seed)",
            mine,
            None if bc is None else BC_REACH * bc,
            "BC's held-out action error on the same frames" if bc is not None else "no BC entry of this seed",
        ),
    ]
