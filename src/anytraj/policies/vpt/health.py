"""VPT's health: its pseudo-labels must help, i.e. VPT's held-out action error below BC's (the same network
trained on the labeled episodes alone), and the inverse dynamics model must beat the constant mean action."""

from __future__ import annotations

from anytraj.policies.health import HealthCheck, HealthInputs, below
from anytraj.policies.vpt.policy import UPSTREAM_KIND


def vpt_health(inputs: HealthInputs) -> list[HealthCheck]:
    mine, bc = inputs.offline_error(), inputs.offline_error("bc")
    idm = inputs.stage_metric(UPSTREAM_KIND, "held-out action MSE, IDM")
    return [
        below(
            "the inverse dynamics model's held-out pseudo-label error below the constant mean action's",
            idm,
            inputs.mean_action_error(),
            "on the held-out action-free episodes' true actions (normalized units)",
        ),
        below(
            "held-out action error below BC's (same seed): the pseudo-labels help",
            mine,
            bc,
            "BC's held-out action error on the same frames" if bc is not None else "no BC entry of this seed",
        ),
    ]
