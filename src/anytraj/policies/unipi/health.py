"""UniPi's and UniPi-Replan's health: the video model's plans must carry information (beat copying the
condition frame on held-out videos, over all pixels and over those that move), and the goal-conditioned policy must use its goals (with the true future
frames as goals clearly below BC's held-out action error; with the generated ones not above it)."""

from __future__ import annotations

from anytraj.policies.health import HealthCheck, HealthInputs, at_most, below

# "Clearly below BC's": the true goals must cut BC's held-out action error by at least this fraction.
GOAL_GAIN = 0.1


def unipi_health(inputs: HealthInputs, kind: str) -> list[HealthCheck]:
    generated, detail = _plan_error(inputs, kind)
    copy = inputs.stage_metric(kind, "held-out MSE, copying the condition frame")
    bc = inputs.offline_error("bc")
    true_goals, own_goals = inputs.offline_error(variant="mse_true_frames"), inputs.offline_error()
    no_bc = "no BC entry of this seed"
    moving = inputs.stage_metric(kind, "held-out generation MSE, moving pixels")
    copy_moving = inputs.stage_metric(kind, "held-out MSE, copying, moving pixels")
    return [
        below("the video model's held-out plans beat copying the condition frame", generated, copy, detail),
        below(
            "... and where the scene moves (what a copy cannot fake)",
            moving,
            copy_moving,
            "pixel MSE in [0, 1] over the pixels whose true value differs from the condition frame's by > 0.05, "
            "the stage's DDIM steps",
        ),
        below(
            f"with the true future frames as goals, held-out action error {GOAL_GAIN:.0%} below BC's",
            true_goals,
            None if bc is None else (1 - GOAL_GAIN) * bc,
            "the policy uses its goals" if bc is not None else no_bc,
        ),
        at_most(
            "with the generated goals, held-out action error not above BC's",
            own_goals,
            bc,
            "the closed loop replayed on the held-out episodes" if bc is not None else no_bc,
        ),
    ]


def _plan_error(inputs: HealthInputs, kind: str) -> tuple[float | None, str]:
    """The held-out MSE of plans at the DDIM step count the policy samples with (chosen on held-out videos and
    kept in its config.json), else the stage's own figure."""
    config = inputs.policy_config or {}
    steps, by_steps = (config.get("model_config") or {}).get("sample_steps"), config.get("sample_steps_held_out_mse")
    if steps is not None and isinstance(by_steps, dict) and str(steps) in by_steps:
        return float(by_steps[str(steps)]), f"pixel MSE in [0, 1] at the policy's {steps} DDIM steps vs the true frames"
    return inputs.stage_metric(kind, "held-out generation MSE"), "pixel MSE in [0, 1], the stage's DDIM steps"
