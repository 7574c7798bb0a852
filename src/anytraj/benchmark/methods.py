"""The benchmark's methods as data: a method = a name, a registered policy, config overrides, and
the upstream stages it is built on.

    Method("atm_nomask", policy="atm", upstream=(("track_transformer", "track_transformer_nomask"),))

reads "ATM, whose track transformer comes from the stage `track_transformer_nomask` instead of the
default one". `--methods atm,bc,constant` picks methods by name: a name defined here, or any
registered policy (then the method is that policy with its defaults). The ablations (the paper's
section 4.3) are groups of variants their plug-ins register (`anytraj.policies.ablations`; ATM's in
policies/atm/ablations.py), generated from the benchmark config.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, replace
from typing import Any

from anytraj.policies import available_policies, policy_needs, policy_spec
from anytraj.policies.ablations import Variant, ablation_variants, registered_ablations


@dataclass(frozen=True)
class Method(Variant):
    """One policy variant (`anytraj.policies.ablations.Variant`: name, policy, overrides, labeled demos, upstream
    sources) as the benchmark runs it."""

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
    """The variants of the ablation groups `cfg.ablations` asks for, as their plug-ins declare them, in the groups'
    registration order."""
    groups = [g for g in registered_ablations() if g in cfg.ablations]
    return [Method(**dataclasses.asdict(v)) for group in groups for v in ablation_variants(group, cfg)]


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
