"""Policies as plug-ins: one folder per method, registered by name on import of this package.

    from anytraj.policies import available_policies, make_policy, train_policy, load_policy

A new method is one folder (`policies/<name>/`: configuration, modeling, what it needs for
training) plus one `register_policy` call in its `__init__.py`, imported below.
"""

# The project's own policies (registration on import).
from anytraj.policies import atm, dp, r3m, unipi, vpt  # noqa: F401
from anytraj.policies.base import Policy, PolicyNeeds, TrainingData
from anytraj.policies.factory import (
    POLICY_TRAIN_DEFAULTS,
    PolicySpec,
    available_policies,
    default_policy,
    labeled_demos,
    load_policy,
    make_policy,
    policy_config,
    policy_needs,
    policy_shorthands,
    policy_spec,
    policy_train_config,
    register_policy,
    train_policy,
    unregister_policy,
)

__all__ = [
    "POLICY_TRAIN_DEFAULTS",
    "Policy",
    "PolicyNeeds",
    "PolicySpec",
    "TrainingData",
    "available_policies",
    "default_policy",
    "labeled_demos",
    "load_policy",
    "make_policy",
    "policy_config",
    "policy_needs",
    "policy_shorthands",
    "policy_spec",
    "policy_train_config",
    "register_policy",
    "train_policy",
    "unregister_policy",
]
