"""ATM (paper section 3.2) and BC, its tracks-zeroed preset with the instruction as input (paper 4.1)."""

from anytraj.policies.atm.configuration_atm import PRESETS, TrackPolicyConfig
from anytraj.policies.atm.policy import ATMPolicy
from anytraj.policies.factory import register_policy

# "track_policy" is the checkpoint type ATM and BC runs have always been saved under.
register_policy("atm", ATMPolicy, model_type="track_policy", presets=PRESETS,
                description="ATM: track-guided policy (early + late fusion, track length 16)")  # fmt: skip
register_policy("bc", ATMPolicy, model_type="track_policy", presets=PRESETS, fixed={"bc_mode": True},
                description="BC: the same network, tracks zeroed, the instruction as input")  # fmt: skip

__all__ = ["ATMPolicy", "TrackPolicyConfig"]
