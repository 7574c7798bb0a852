"""UniPi (Du et al. 2023, as AVDC implements it) and UniPi-Replan (paper appendix): a language-conditioned video
diffusion model pre-trained on every training video proposes image sub-goals; a goal-conditioned policy trained
on the labeled episodes follows them (one 7-frame plan per episode, or the frame 8 steps ahead every 8 steps)."""

from functools import partial

from anytraj.policies.bench_hooks import register_bench_command
from anytraj.policies.factory import register_policy
from anytraj.policies.unipi import video_model
from anytraj.policies.unipi.bench import BENCH_COMMAND
from anytraj.policies.unipi.configuration_unipi import PRESETS, UniPiPolicyConfig, VideoModelConfig
from anytraj.policies.unipi.health import unipi_health
from anytraj.policies.unipi.modeling_unipi import GoalConditionedNet, VideoDiffusionModel
from anytraj.policies.unipi.policy import UniPiPolicy
from anytraj.policies.upstream import UpstreamStage, register_upstream

register_policy(
    "unipi",
    UniPiPolicy,
    model_type="unipi_policy",
    presets=PRESETS,
    fixed={"replan": False},
    description="UniPi: a video diffusion model's 7-frame plan from the first frame, followed open loop "
    "by a goal-conditioned policy (sub-goal i until done)",
    health=partial(unipi_health, kind=video_model.PLAN_KIND),
)
register_policy(
    "unipi_replan",
    UniPiPolicy,
    model_type="unipi_policy",
    presets=PRESETS,
    fixed={"replan": True},
    description="UniPi-Replan: the video model predicts the frame 8 steps ahead every 8 steps; "
    "the same goal-conditioned policy follows it",
    health=partial(unipi_health, kind=video_model.REPLAN_KIND),
)
register_bench_command(BENCH_COMMAND)
for _kind, _what in (
    (video_model.PLAN_KIND, "7 frames spaced evenly to the episode end"),
    (video_model.REPLAN_KIND, "the frame 8 steps ahead"),
):
    register_upstream(
        UpstreamStage(
            kind=_kind,
            description=f"UniPi's language-conditioned video diffusion model (AVDC's recipe, 32 px, in-domain) on every "
            f"training video: a frame + the instruction -> {_what}",
            config=partial(video_model.stage_config, _kind),
            run=video_model.run_stage,
            checkpoint=video_model.stage_checkpoint,
        )
    )

__all__ = ["GoalConditionedNet", "UniPiPolicy", "UniPiPolicyConfig", "VideoDiffusionModel", "VideoModelConfig"]
