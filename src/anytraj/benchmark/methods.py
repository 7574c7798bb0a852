"""The benchmark's methods as data: a method = a name, a registered policy, config overrides, and
the upstream stages it is built on.

    Method("atm_nomask", policy="atm", upstream=(("track_transformer", "track_transformer_nomask"),))

reads "ATM, whose track transformer comes from the stage `track_transformer_nomask` instead of the
default one". `--methods atm,bc,constant` picks methods by name: a name defined here, or any
registered policy (then the method is that policy with its defaults). The ablations of the paper's
section 4.3 are generated from the benchmark config.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

from anytraj.policies import available_policies, policy_needs, policy_spec

# Ablation groups (paper section 4.3); each adds methods that reuse every shared stage.
ABLATIONS = ("labeled", "track_length", "masking", "fusion", "videos")


@dataclass(frozen=True)
class Method:
    """One policy variant: its name in results.json and how it is built."""

    name: str
    policy: str  # a registered policy name (`anytraj.policies.available_policies()`)
    description: str = ""
    overrides: tuple[tuple[str, Any], ...] = ()  # policy config fields
    labeled_per_task: int | None = None  # None: the benchmark's labeled_per_task
    # (kind, stage) pairs: where a needed upstream kind comes from when not from the stage of the same name
    upstream: tuple[tuple[str, str], ...] = ()

    def upstream_stages(self, preset: str, shared_overrides: dict[str, Any] | None = None) -> dict[str, str]:
        """kind -> stage name of every upstream stage this method's policy needs (with the benchmark's
        `shared_overrides` under its own)."""
        sources = dict(self.upstream)
        needs = policy_needs(self.policy, preset, **{**(shared_overrides or {}), **dict(self.overrides)})
        return {kind: sources.get(kind, kind) for kind in needs.upstream}


def _builtin(name: str) -> Method:
    return Method(name, name, policy_spec(name).description)


def method_by_name(name: str) -> Method:
    """A method named on the command line: a registered policy with its defaults."""
    if name not in available_policies():
        raise ValueError(f"unknown method {name!r}; methods are registered policies: {available_policies()}")
    return _builtin(name)


def ablation_methods(cfg: Any) -> list[Method]:
    """The variants of the ablation groups `cfg.ablations` asks for (ATM and BC based)."""
    methods = []
    if "labeled" in cfg.ablations:
        for n in cfg.ablation_labeled:
            methods.append(Method(f"atm_labeled{n}", "atm", f"ATM with {n} labeled demos per task", labeled_per_task=n))
            methods.append(Method(f"bc_labeled{n}", "bc", f"BC with {n} labeled demos per task", labeled_per_task=n))
    if "track_length" in cfg.ablations:
        for n in cfg.ablation_track_lengths:
            methods.append(Method(f"atm_track{n}", "atm", f"ATM given the first {n} of 16 track steps",
                                  overrides=(("track_length", n),)))  # fmt: skip
    if "masking" in cfg.ablations:
        methods.append(Method("atm_nomask", "atm", "ATM whose track transformer was trained without image masking",
                              upstream=(("track_transformer", "track_transformer_nomask"),)))  # fmt: skip
    if "fusion" in cfg.ablations:
        methods.append(Method("atm_early", "atm", "ATM, tracks only as spatial tokens (early fusion)",
                              overrides=(("late_fusion", False),)))  # fmt: skip
        methods.append(Method("atm_late", "atm", "ATM, tracks only at the action head (late fusion)",
                              overrides=(("early_fusion", False),)))  # fmt: skip
    if "videos" in cfg.ablations:  # which videos the track transformer learns from (paper section 4.2)
        methods.append(Method("atm_own_videos", "atm", "ATM whose track transformer saw only the evaluated tasks' "
                              "videos", upstream=(("track_transformer", "track_transformer_own_videos"),)))  # fmt: skip
        methods.append(Method("atm_other_videos", "atm", "ATM whose track transformer saw only the other tasks' "
                              "videos (e.g. another arm's)",
                              upstream=(("track_transformer", "track_transformer_other_videos"),)))  # fmt: skip
    return methods


def methods_for(cfg: Any) -> list[Method]:
    """The methods `cfg.methods` names (default ATM and BC), then the requested ablation variants; each with the
    config fields `cfg.method_overrides` gives it (e.g. {"vpt": {"pseudo_ratio": 1.0}}) after its own."""
    methods = [method_by_name(name) for name in cfg.methods]
    methods += ablation_methods(cfg)
    names = [m.name for m in methods]
    if len(set(names)) != len(names):
        raise ValueError(f"methods {names} name a method twice")
    given = getattr(cfg, "method_overrides", None) or {}
    unknown = sorted(set(given) - set(names))
    if unknown:
        raise ValueError(f"method_overrides names {unknown}, which this benchmark does not run (methods: {names})")
    return [replace(m, overrides=m.overrides + tuple(given.get(m.name, {}).items())) for m in methods]
