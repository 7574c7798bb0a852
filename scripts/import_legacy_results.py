"""Turn a results folder written before results accumulated (results.json + report.html + the track
transformer checkpoint) into entries that `anytraj benchmark --results DIR` extends.

    .venv/bin/python scripts/import_legacy_results.py docs/results/mw10 --checkpoint docs/results/mw10/tt_small  (since moved to upstream/track_transformer/checkpoint)

The fingerprints are the ones the current code computes for the folder's recorded configuration
(`results.json["config"]`, with the dataset the benchmark's own deterministic collection), so a
later benchmark with that configuration skips these (method, seed) entries and restores the track
transformer instead of training it. That is right only because the stage code did not change the
numbers (the tiny pipeline gave identical results before and after the plug-in refactor, compared
in issue 10's note). Per-episode records were not kept by the old format: each imported eval.json
holds the per-task counts, and the rollout videos that report.html embedded.
"""

from __future__ import annotations

import argparse
import base64
import json
import re
import shutil
import tempfile
from pathlib import Path

from anytraj.benchmark.methods import methods_for
from anytraj.benchmark.pipeline import BenchmarkConfig, _store_info, plan_benchmark, write_results
from anytraj.benchmark.stages import StageRunner
from anytraj.benchmark.store import ResultsStore
from anytraj.config_io import dataclass_from_dict, write_json_atomic


def embedded_videos(report_html: Path) -> dict[str, dict[str, bytes]]:
    """method -> {file name: mp4 bytes} of the videos a self-contained report embeds."""
    pattern = re.compile(r'src="data:video/mp4;base64,([^"]+)"></video><figcaption>([^:<]+): ([^<]+)</figcaption>')
    found: dict[str, dict[str, bytes]] = {}
    for data, method, name in pattern.findall(report_html.read_text()):
        found.setdefault(method, {})[name] = base64.b64decode(data)
    return found


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("folder", type=Path, help="a results folder with results.json (and report.html)")
    parser.add_argument("--checkpoint", type=Path, required=True, help="the track transformer it was made with")
    args = parser.parse_args()
    legacy = json.loads((args.folder / "results.json").read_text())
    shutil.copy2(args.folder / "results.json", args.folder / "results_legacy.json")
    config = {**legacy["config"], "dataset": None, "results": str(args.folder)}
    cfg = dataclass_from_dict(BenchmarkConfig, config, check_types=False)
    store = ResultsStore(args.folder)
    videos = embedded_videos(args.folder / "report.html") if (args.folder / "report.html").exists() else {}
    with tempfile.TemporaryDirectory() as tmp:
        plan = plan_benchmark(cfg, tmp, store, progress=False)
        track = plan.upstream["track_transformer"]
        store.save_upstream("track_transformer", track.fp, {"checkpoint": args.checkpoint},
                            {"config": track.config, "imported": "results_legacy.json"})  # fmt: skip
        track_eval = Path(tmp) / "track_eval.json"
        write_json_atomic(track_eval, {"results": legacy["track_prediction"], "imported": "results_legacy.json"})
        store.save_upstream("track_eval", plan.track_eval.fp, {"track_eval.json": track_eval}, {"imported": True})
        for method, seed, train, evaluation, offline in plan.runs:
            seed_result = legacy["methods"].get(method.name, {}).get("seeds", {}).get(str(seed))
            if seed_result is None:
                continue
            evals = Path(tmp) / "evals"
            evals.mkdir(exist_ok=True)
            clips = evals / f"{method.name}_videos"
            clips.mkdir(exist_ok=True)
            episodes = []
            for name, data in (videos.get(method.name, {}) if seed == 0 else {}).items():
                (clips / name).write_bytes(data)
                episodes.append({"task": name.split("_ep")[0], "video": str(clips / name)})
            tasks = {t: {**c, "success_rate": c["successes"] / c["episodes"]} for t, c in seed_result["tasks"].items()}
            write_json_atomic(evals / f"{method.name}.json", {"tasks": tasks, "episodes": episodes,
                                                              "imported": "results_legacy.json"})  # fmt: skip
            write_json_atomic(evals / f"{method.name}.offline.json", legacy["offline_action_mse"][method.name][str(seed)])
            info = _store_info(cfg, method, train, evaluation, offline, plan.data, legacy.get("command", ""))
            info.update(date=legacy["date"], versions=legacy["versions"], imported="results_legacy.json")
            store.save_entry(method.name, seed, info, evals / f"{method.name}.json",
                             evals / f"{method.name}.offline.json", clips, None)  # fmt: skip
        planned = {(m.name, seed): evaluation.fp for m, seed, _, evaluation, _ in plan.runs}
        runner = StageRunner(tmp)
        notes = [f"Imported from results_legacy.json (run on {legacy['date']}, command `{legacy.get('command', '')}`) "
                 "by scripts/import_legacy_results.py; its stage wall times are there."]  # fmt: skip
        write_results(cfg, args.folder, runner, methods_for(cfg), legacy.get("command", ""), store, planned,
                      plan.protocol, notes=notes)  # fmt: skip
    print(f"{args.folder}: {len(store.entries())} entries")


if __name__ == "__main__":
    main()
