"""R3M-finetune's health: the pre-trained encoder must have learned time order (held-out time-contrastive
accuracy above the untrained encoder's) and its pre-training must have converged (loss flat at the end)."""

from __future__ import annotations

from anytraj.policies.health import HealthCheck, HealthInputs, above, flat_curve
from anytraj.policies.r3m.policy import UPSTREAM_KIND


def r3m_health(inputs: HealthInputs) -> list[HealthCheck]:
    trained = inputs.stage_metric(UPSTREAM_KIND, "held-out time-contrastive accuracy")
    untrained = inputs.stage_metric(UPSTREAM_KIND, "held-out time-contrastive accuracy, untrained encoder")
    curve = inputs.curves.get(UPSTREAM_KIND, [])
    # by the converge rule the stage is validated on held-out videos: its curve is the one that must be flat
    key, where = ("valid/loss", "held-out") if any("valid/loss" in e for e in curve) else ("train/loss", "training")
    return [
        above(
            "held-out time-contrastive accuracy above the untrained encoder's",
            trained,
            untrained,
            "how often s1 is nearer to s0 than s2 for frames s0 < s1 < s2 of held-out videos (chance 0.5)",
        ),
        flat_curve(
            f"pre-training converged: its {where} loss improved < 1 % over the last 20 % of its steps", curve, key
        ),
    ]
