"""The "Baseline health" of a results folder: each shown method's registered checks (policies/health.py), run
on what its entries measured on held-out data, written into each entry folder as `health.json` and into
results.json as `health` for the report, which marks a method whose check failed in every table."""

from __future__ import annotations

from typing import Any

from anytraj.atomic import write_json_atomic
from anytraj.benchmark.store import ResultsStore, read_json, read_jsonl
from anytraj.policies.factory import policy_spec
from anytraj.policies.health import HealthInputs, summarize_health

HEALTH_FILE = "health.json"
FAILED_MARK = "†"  # after a method's name in the report's tables when one of its checks failed


def assemble_health(results: dict[str, Any], store: ResultsStore | None) -> dict[str, dict[str, Any]]:
    """method -> {"policy", "seeds": {seed: [check, ...]}, "passed": True | False | None} for every shown method
    whose policy registered health checks; with a store, each entry folder also gets its seed's health.json."""
    offline = {
        m: {int(s): r for s, r in seeds.items()} for m, seeds in (results.get("offline_action_mse") or {}).items()
    }
    pretraining = {kind: entry.get("summary") or {} for kind, entry in (results.get("pretraining") or {}).items()}
    curves = {} if store is None else {k: read_jsonl(store.upstream_dir(k) / "metrics.jsonl") for k in pretraining}
    health: dict[str, dict[str, Any]] = {}
    for method, info in (results.get("methods") or {}).items():
        try:
            rule = policy_spec(info.get("policy", method)).health
        except ValueError:  # a policy registered where the results were made, not here
            continue
        if rule is None:
            continue
        seeds = {}
        for seed in sorted(int(s) for s in info.get("seeds", {})):
            folder = None if store is None else store.entry_dir(method, seed)
            config = None if folder is None else read_json(folder / "policy" / "config.json")
            inputs = HealthInputs(method, seed, offline, pretraining, curves, config)
            checks = [c.to_dict() for c in rule(inputs)]
            seeds[str(seed)] = checks
            if folder is not None and folder.is_dir():
                write_json_atomic(
                    folder / HEALTH_FILE,
                    {"method": method, "seed": seed, "checks": checks, "passed": summarize_health(checks)},
                )
        every = [c for checks in seeds.values() for c in checks]
        health[method] = {"policy": info.get("policy", method), "seeds": seeds, "passed": summarize_health(every)}
    return health


def failed_methods(results: dict[str, Any]) -> set[str]:
    return {m for m, h in (results.get("health") or {}).items() if h.get("passed") is False}
