"""ATM (paper section 3.2) and BC, its tracks-zeroed preset with the instruction as input (paper 4.1), and the
track transformer's upstream stages (stage.py)."""

from anytraj.models import TRACK_TRANSFORMER_TYPE
from anytraj.policies.ablations import ExperimentMethods, register_ablation, register_experiment
from anytraj.policies.atm import stage
from anytraj.policies.atm.ablations import ABLATION_GROUPS
from anytraj.policies.atm.policy import ATMPolicy
from anytraj.policies.common.configuration_track_policy import PRESETS, TrackPolicyConfig
from anytraj.policies.factory import register_policy
from anytraj.policies.upstream import UpstreamStage, chosen_checkpoint, register_upstream

# "track_policy" is the checkpoint type ATM and BC runs have always been saved under.
register_policy(
    "atm",
    ATMPolicy,
    model_type="track_policy",
    presets=PRESETS,
    default=True,
    description="ATM: track-guided policy (early + late fusion, track length 16)",
)
register_policy(
    "bc",
    ATMPolicy,
    model_type="track_policy",
    presets=PRESETS,
    fixed={"bc_mode": True},
    shorthand="bc",
    description="BC: the same network, tracks zeroed, the instruction as input",
)

_DESCRIPTIONS = {
    "track_transformer": "the track transformer, on every episode's video (seed 0)",
    "track_transformer_nomask": "the track transformer without the image-masking objective (the masking ablation)",
    "track_transformer_own_videos": "the track transformer on the evaluated tasks' videos only",
    "track_transformer_other_videos": "the track transformer on the dataset's other tasks' videos only",
}
for _kind, (_, _videos) in stage.TRACK_STAGES.items():
    _main = _kind == "track_transformer"  # only the main stage can be given a trained one, and is evaluated
    register_upstream(
        UpstreamStage(
            kind=_kind,
            description=_DESCRIPTIONS[_kind],
            config=stage.config_of(_kind),
            run=stage.run_stage,
            checkpoint=chosen_checkpoint,
            videos=_videos,
            reads_tracks=True,
            given_by=stage.GIVEN_BY if _main else None,
            model_type=TRACK_TRANSFORMER_TYPE,
            evaluation=stage.TRACK_EVALUATION if _main else None,
        )
    )

for _group, _variants in ABLATION_GROUPS.items():
    register_ablation(_group, _variants)

# The benchmark's default comparison, and the cross-embodiment experiment (the paper's section 4.4): ATM and BC
# with the videos ablation. BC and ATM on the target's own videos read none of the source's videos.
register_experiment("comparison", ExperimentMethods(methods=("atm", "bc")))
register_experiment(
    "cross_embodiment",
    ExperimentMethods(
        methods=("atm", "bc"),
        ablations=("videos",),
        source_free=("bc", "atm_own_videos"),
        trained_beside_reused=("atm",),
    ),
)

__all__ = ["ATMPolicy", "TrackPolicyConfig"]
