"""results.json and the report, assembled from the results folder's entries: this run's methods where their
entry is the one the configuration makes, the other methods made under the same protocol, the upstream stages'
summaries and held-out evaluations, and the provenance (software versions, CPU)."""

from __future__ import annotations

import json
import os
import platform
from datetime import date
from importlib import metadata
from pathlib import Path
from typing import Any

from anytraj.atomic import write_json_atomic
from anytraj.benchmark.config import BenchmarkConfig, given_checkpoint
from anytraj.benchmark.health import assemble_health
from anytraj.benchmark.methods import Method
from anytraj.benchmark.stages import FINGERPRINT_SCHEMA, StageRunner
from anytraj.benchmark.store import ResultsStore, without_superseded
from anytraj.policies.upstream import registered_upstream, upstream_stage


def training_summary(metrics: Path) -> dict[str, Any]:
    """Where a run stopped and why, from its metrics.jsonl: steps, epochs, the validations (epoch, loss), the
    best one (what was evaluated under the "converge" budget) and whether early stopping ended it."""
    entries = [json.loads(line) for line in metrics.read_text().splitlines() if line.strip()]
    valid = [(e["epoch"] + 1, e["valid/loss"]) for e in entries if e.get("valid/loss") is not None]
    best = min(valid, key=lambda v: v[1]) if valid else None
    steps = max((e["step"] for e in entries), default=0)
    epochs = max((e["epoch"] + 1 for e in entries if "epoch" in e), default=0)
    return {
        "steps": steps,
        "epochs": epochs,
        "stopped_early": any(e.get("early_stop") for e in entries),
        "validations": [list(v) for v in valid],
        "best_epoch": best[0] if best else None,
        "best_valid_loss": best[1] if best else None,
    }


def write_results(
    cfg: BenchmarkConfig,
    out: Path,
    runner: StageRunner,
    methods: list[Method],
    command: str,
    store: ResultsStore,
    planned: dict[tuple[str, int], str],
    protocol: str,
    notes: list[str] | None = None,
    upstream: dict[str, str] | None = None,
) -> dict:
    """results.json + report from the results folder's entries: this run's methods where their entry
    is the one this configuration makes, and other methods' entries made under the same protocol.
    `upstream` (stage -> fingerprint) names this run's upstream stages, whose stored summaries go under
    "pretraining" (with those of stages the other shown methods were trained on)."""
    from anytraj.benchmark.report import write_report

    names = [m.name for m in methods]
    chosen: dict[str, dict[int, dict]] = {}
    left_out = []
    for entry in store.entries():
        name, seed = entry["method"], int(entry["seed"])
        if name in names:
            ok = planned.get((name, seed)) == entry.get("eval_fingerprint")
        else:
            ok = entry.get("protocol_fingerprint") == protocol
        if ok:
            chosen.setdefault(name, {})[seed] = entry
        elif name not in names:
            left_out.append(f"{name} seed {seed}")
    order = [n for n in names if n in chosen] + sorted(n for n in chosen if n not in names)
    results: dict[str, Any] = {
        "name": out.name,
        "command": command,
        "date": date.today().isoformat(),
        "config": cfg.to_dict(),
        "versions": software_versions(),
        "methods": {},
        **{e.results_key: None for e in stage_evaluations().values()},  # "track_prediction": the track error
        "offline_action_mse": {},  # method -> seed -> {"split", "errors": {task | "all": {"mse", ...}}}
        "stages": runner.stage_times(),
        "protocol_fingerprint": protocol,
    }
    results["notes"] = list(notes or [])
    if left_out:
        results["notes"].append(
            f"Entries of the results folder made under another protocol are not shown: {', '.join(left_out)}."
        )
    without_superseded(results, store)  # the note (the methods shown come from current entries only)
    stale_schema = store.schema_mismatches()
    if stale_schema:
        results["notes"].append(
            f"Entries fingerprinted under another schema than this code's ({FINGERPRINT_SCHEMA}) can never match a "
            f"configuration and are re-made when asked for: {', '.join(stale_schema)}."
        )
    for name in order:
        seeds, offline = {}, {}
        for seed, entry in sorted(chosen[name].items()):
            folder = entry["dir"]
            result = json.loads((folder / "eval.json").read_text())
            tasks = {t: {"episodes": r["episodes"], "successes": r["successes"]} for t, r in result["tasks"].items()}
            videos = [str((folder / e["video"]).relative_to(store.root)) for e in result["episodes"] if e.get("video")]
            seeds[str(seed)] = {"tasks": tasks, "videos": videos}
            offline[str(seed)] = json.loads((folder / "offline.json").read_text())
        results["methods"][name] = {
            "description": chosen[name][min(chosen[name])].get("description", ""),
            "policy": chosen[name][min(chosen[name])].get("policy", name),
            "seeds": seeds,
        }
        results["offline_action_mse"][name] = offline
        training = {str(seed): e["training"] for seed, e in sorted(chosen[name].items()) if e.get("training")}
        if training:  # where each policy stopped (entries made before this record have none)
            results.setdefault("training", {})[name] = training
    for stage, evaluation in stage_evaluations().items():  # this run's, else the results folder's
        found = out / f"{evaluation.name}.json"
        if not found.exists():
            found = store.upstream_dir(evaluation.name) / f"{evaluation.name}.json"
        if found.exists() and not given_checkpoint(cfg, stage):  # a given stage is not evaluated
            results[evaluation.results_key] = json.loads(found.read_text())["results"]
    used = {
        stage
        for seeds in chosen.values()
        for e in seeds.values()
        for stage in e["train_config"].get("upstream", {}).values()
    }
    results["pretraining"] = _stage_summaries(store, dict(upstream or {}), used)
    results["health"] = assemble_health(results, store)  # also each entry's health.json
    write_json_atomic(store.root / "results.json", results)
    write_report(results, store.root)
    if store.root.resolve() != out.resolve():  # the run folder gets the same, video links pointing into the store
        here = json.loads(json.dumps(results))
        for entry in here["methods"].values():
            for seed_result in entry["seeds"].values():
                seed_result["videos"] = [os.path.relpath(store.root / v, out) for v in seed_result["videos"]]
        write_json_atomic(out / "results.json", here)
        write_report(here, out)
    return results


def stage_evaluations() -> dict[str, Any]:
    """stage -> its StageEvaluation, for every registered upstream stage that declares one."""
    return {k: upstream_stage(k).evaluation for k in registered_upstream() if upstream_stage(k).evaluation}


def given_stage(field_name: str) -> str:
    """'The <stage> stage' that BenchmarkConfig field `field_name` gives."""
    kinds = [k for k in registered_upstream() if upstream_stage(k).given_by == field_name]
    return f"The {', '.join(kinds)} stage"


def _stage_summaries(store: ResultsStore, planned: dict[str, str], used: set[str]) -> dict[str, dict[str, Any]]:
    """stage -> {"description", "summary"} of every stored upstream stage with a summary: those of this run
    when their fingerprint is the planned one, and those the shown entries were trained on."""
    found = {}
    for stage in sorted(set(planned) | used):
        info = store.upstream(stage, planned[stage]) if stage in planned else store.upstream_dir(stage)
        entry = json.loads((info / "entry.json").read_text()) if info and (info / "entry.json").exists() else {}
        if entry.get("summary") is not None:
            found[stage] = {"description": entry.get("description", ""), "summary": entry["summary"]}
    return found


def software_versions() -> dict[str, str]:
    from anytraj import mkl_vendor
    from anytraj.training.precision import inference_precision

    versions = {
        "python": platform.python_version(),
        "platform": platform.platform(),
        "cpu": _cpu_model(),
        "inference_precision": inference_precision(),
        "mkl_avx512_on_amd": mkl_vendor.status(),
    }
    for package in ("anytraj", "torch", "mujoco", "metaworld", "numpy", "h5py", "transformers"):
        try:
            versions[package] = metadata.version(package)
        except metadata.PackageNotFoundError:
            versions[package] = "not installed"
    return versions


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()
