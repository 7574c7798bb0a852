"""The benchmark report: success table, chart, track errors and stage times, as Markdown and HTML.

Everything is computed from the `results` dict that `anytraj benchmark` writes as results.json,
so a report can be rebuilt from a finished (or partial) run folder. The HTML file is
self-contained (inline CSS, the chart and a few videos embedded as base64) so that it can be
sent as an email attachment.
"""

from __future__ import annotations

import base64
import html
import io
import json
from pathlib import Path
from typing import Any

import numpy as np

from anytraj.atomic import write_bytes_atomic, write_text_atomic
from anytraj.benchmark.health import FAILED_MARK, failed_methods

# Aggregate rows of `anytraj eval-tracks`, shown before the per-task rows.
TRACK_SUMMARY_ROWS = (
    "all",
    "all (agentview)",
    "all (eye_in_hand)",
    "agentview, moving points",
    "agentview, static points",
    "eye_in_hand, moving points",
    "eye_in_hand, static points",
)
MISSING = "–"

Table = tuple[list[str], list[list[str]]]  # header, rows

# ---------------------------------------------------------------------------------------------
# Numbers


def _seed_rates(method: str, seed: str, seed_result: dict) -> dict[str, float]:
    """Success rate per task of one seed, checking the counts."""
    tasks = seed_result.get("tasks") or {}
    if not tasks:
        raise ValueError(f"method {method!r} seed {seed!r}: no tasks")
    rates = {}
    for task, counts in tasks.items():
        episodes, successes = counts["episodes"], counts["successes"]
        if episodes <= 0 or not 0 <= successes <= episodes:
            raise ValueError(
                f"method {method!r} seed {seed!r} task {task!r}: {successes} successes in {episodes} episodes"
            )
        rates[task] = successes / episodes
    return rates


def _summarize_method(method: str, seeds: dict[str, dict]) -> dict[str, Any]:
    per_seed: dict[str, float] = {}
    task_rates: dict[str, list[float]] = {}
    totals: dict[str, list[int]] = {}  # task -> [episodes, successes]
    for seed, seed_result in seeds.items():
        rates = _seed_rates(method, seed, seed_result)
        per_seed[seed] = float(np.mean(list(rates.values())))
        for task, rate in rates.items():
            task_rates.setdefault(task, []).append(rate)
            counts = seed_result["tasks"][task]
            total = totals.setdefault(task, [0, 0])
            total[0] += counts["episodes"]
            total[1] += counts["successes"]
    tasks = {
        task: {
            "mean": float(np.mean(rates)),
            "std": float(np.std(rates)),
            "episodes": totals[task][0],
            "successes": totals[task][1],
        }
        for task, rates in task_rates.items()
    }
    values = list(per_seed.values())
    return {
        "mean": float(np.mean(values)),
        "std": float(np.std(values)),
        "seeds": len(values),
        "per_seed": per_seed,
        "tasks": tasks,
    }


def summarize(results: dict) -> dict[str, dict[str, Any]]:
    """Success per method: mean/std over seeds of the seed's mean task rate, and per task.

    Methods without any seed result yet (a partial run) are left out.
    """
    return {
        method: _summarize_method(method, entry["seeds"])
        for method, entry in results.get("methods", {}).items()
        if entry.get("seeds")
    }


def _all_tasks(summary: dict[str, dict]) -> list[str]:
    """Tasks over all methods, in first-seen order."""
    tasks: dict[str, None] = {}
    for s in summary.values():
        tasks.update(dict.fromkeys(s["tasks"]))
    return list(tasks)


# ---------------------------------------------------------------------------------------------
# Text formatting


def _pct(mean: float, std: float, seeds: int) -> str:
    # A spread over one seed says nothing, so it is not shown.
    return f"{100 * mean:.0f} ± {100 * std:.0f} %" if seeds > 1 else f"{100 * mean:.0f} %"


def _duration(seconds: float) -> str:
    h, rest = divmod(round(seconds), 3600)
    m, s = divmod(rest, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"


def _seeds_phrase(summary: dict[str, dict]) -> str:
    counts = {method: s["seeds"] for method, s in summary.items()}
    most = max(counts.values())
    fewer = ", ".join(f"{method}: {n}" for method, n in counts.items() if n < most)
    phrase = f"{most} seed" + ("s" if most != 1 else "")
    return f"{phrase} ({fewer})" if fewer else phrase


def _episodes_phrase(results: dict) -> str:
    counts = {
        counts["episodes"]
        for entry in results.get("methods", {}).values()
        for seed_result in (entry.get("seeds") or {}).values()
        for counts in (seed_result.get("tasks") or {}).values()
    }
    if not counts:
        return "no episodes"
    low, high = min(counts), max(counts)
    return f"{low} episodes" if low == high else f"{low}–{high} episodes"


def _table_caption(results: dict, summary: dict[str, dict]) -> str:
    return f"Success rate, mean ± std over {_seeds_phrase(summary)}, {_episodes_phrase(results)} per task per seed."


def _success_table(summary: dict[str, dict]) -> Table:
    """The last row is the mean over tasks; renderers show it in bold."""
    methods = list(summary)
    rows = []
    for task in _all_tasks(summary):
        row = [task]
        for m in methods:
            t = summary[m]["tasks"].get(task)
            row.append(_pct(t["mean"], t["std"], summary[m]["seeds"]) if t else MISSING)
        rows.append(row)
    rows.append(["mean"] + [_pct(summary[m]["mean"], summary[m]["std"], summary[m]["seeds"]) for m in methods])
    return ["task", *methods], rows


def _track_cell(row: dict, field: str) -> str:
    value = row.get(field)
    if value is None:
        return MISSING
    return str(value) if field == "windows" else f"{value:.2f}"


def _track_table(track_prediction: dict[str, dict]) -> Table:
    """Aggregate rows first, then everything else (the tasks) in the given order."""
    keys = [k for k in TRACK_SUMMARY_ROWS if k in track_prediction]
    keys += [k for k in track_prediction if k not in TRACK_SUMMARY_ROWS]
    fields = ("windows", "ade_px", "stay_ade_px", "fde_px", "stay_fde_px")
    rows = [[key, *(_track_cell(track_prediction[key] or {}, f) for f in fields)] for key in keys]
    return ["rows", "windows", "ADE px", "stay-still ADE px", "FDE px", "stay-still FDE px"], rows


def _stage_table(stages: list[dict]) -> Table:
    """The last row is the total of the recorded seconds; renderers show it in bold."""

    def how(s: dict) -> str:
        return "from results" if s.get("source") == "results" else "cached" if s.get("skipped") else ""

    rows = [[s["name"], _duration(s["seconds"]), how(s)] for s in stages]
    cached = sum(bool(s.get("skipped")) for s in stages)
    total = sum(s["seconds"] for s in stages)
    rows.append(["total", _duration(total), f"{cached} of {len(stages)} cached" if cached else ""])
    return ["stage", "wall time", ""], rows


TRAINING_TEXT = (
    "How long each policy trained and where it stopped: after every epoch its action error on the "
    'held-out episodes (normalized units), the checkpoint of the lowest evaluated; "early stop": that '
    'error stopped improving by the budget rule before the epoch cap; "cap": it ran to the cap '
    "(it may not have converged)."
)


def _training_table(training: dict[str, dict[str, dict]]) -> Table:
    rows = []
    for method, seeds in training.items():
        for seed, t in sorted(seeds.items()):
            best = MISSING if t.get("best_valid_loss") is None else f"{t['best_valid_loss']:.4f}"
            stop = "early stop" if t.get("stopped_early") else "cap" if t.get("validations") else "fixed steps"
            rows.append(
                [
                    method,
                    seed,
                    str(t.get("epochs", MISSING)),
                    str(t.get("steps", MISSING)),
                    str(t.get("best_epoch") or MISSING),
                    best,
                    stop,
                ]
            )
    return ["method", "seed", "epochs", "steps", "best epoch", "held-out error (best)", "stopped by"], rows


def training_curves_png(training: dict[str, dict[str, dict]]) -> bytes | None:
    """Held-out error against epochs, a line per (method, seed), the chosen epoch marked; None without curves."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    curves = {
        (m, s): t["validations"] for m, seeds in training.items() for s, t in seeds.items() if t.get("validations")
    }
    if not curves:
        return None
    fig = Figure(figsize=(7.0, 4.0))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    colors = {m: f"C{i}" for i, m in enumerate(training)}
    for (method, seed), points in sorted(curves.items()):
        epochs, losses = zip(*points, strict=True)
        style = "-" if seed == min(training[method]) else "--"
        ax.plot(epochs, losses, style, color=colors[method], label=f"{method} seed {seed}", linewidth=1.2)
        best = training[method][seed].get("best_epoch")
        if best is not None:
            ax.plot([best], [dict(points)[best]], "o", color=colors[method], markersize=4)
    ax.set_xlabel("epoch (passes over the method's training data)")
    ax.set_ylabel("held-out action error")
    ax.set_yscale("log")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", bbox_to_anchor=(1.0, 1.0), frameon=False, fontsize=8)
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=120, bbox_inches="tight")
    return buffer.getvalue()


def _mean_std(values: list[float]) -> str:
    return f"{np.mean(values):.3f} ± {np.std(values):.3f}" if len(values) > 1 else f"{values[0]:.3f}"


# Labels of the per-policy variants of the held-out action error (`Policy.offline_errors`); others show their key.
OFFLINE_VARIANTS = {"mse": "held-out action MSE", "mse_static_tracks": "with tracks held still",
                    "mse_mean_action": "constant mean action"}  # fmt: skip


def offline_on_tasks(errors: dict[str, dict], tasks: set[str]) -> dict[str, float]:
    """The held-out errors over `tasks` only: errors["all"] when no other task is in it, else the frame-weighted
    mean of those tasks' rows (a dataset with videos of tasks that are not evaluated, e.g. another arm's)."""
    rows = [errors[t] for t in sorted(tasks) if t in errors]
    if not rows or len(rows) == len(errors) - 1:  # none of them, or every task but "all"
        return errors["all"]
    frames = sum(r["frames"] for r in rows)
    variants = [k for k in rows[0] if k != "frames" and all(k in r for r in rows)]
    return {**{v: sum(r[v] * r["frames"] for r in rows) / frames for v in variants}, "frames": frames}


def _offline_table(offline: dict[str, dict], tasks: set[str]) -> Table:
    """Held-out action MSE per method (mean ± std over seeds) on the evaluated `tasks`, and each extra variant
    a policy reports (e.g. ATM with the tracks held still); "-" where a method has none."""
    variants: dict[str, None] = {"mse": None}
    for seeds in offline.values():
        for s in seeds.values():
            variants.update(dict.fromkeys(k for k in s["errors"]["all"] if k != "frames"))
    header = ["method", "seeds"] + [OFFLINE_VARIANTS.get(v, v) for v in variants]
    rows = []
    for method, seeds in offline.items():
        overall = [offline_on_tasks(s["errors"], tasks) for s in seeds.values()]
        row = [method, str(len(overall))]
        for variant in variants:
            values = [e[variant] for e in overall if variant in e]
            row.append(_mean_std(values) if values else "-")
        rows.append(row)
    return header, rows


OFFLINE_TEXT = (
    "MSE of the policy's action at the newest frame of each window against the expert's, in normalized action "
    "units, on held-out action-free episodes (their actions are kept for analysis only). 'Held still': the "
    "same ATM policy given tracks in which every point stays where it is; the gap is how much it relies "
    "on the predicted motion. 'Constant mean action': always predicting the training data's mean action, the bar "
    "a policy must clear (entries made before it was measured show '-'). Only the evaluated tasks' held-out episodes count (a dataset may hold videos "
    "of others, e.g. another arm's)."
)


PRETRAINING_TEXT = "Upstream stages other than the track transformer, trained once (seed 0) and shared by every seed."


HEALTH_TEXT = (
    f"Each baseline's checks on held-out data, declared by its plug-in: does it do what its method is for "
    f"before its success is compared? {FAILED_MARK} marks a method with a failed check in every table of "
    f"this report: its numbers are not evidence for or against tracks. Measured and bar: means over seeds; "
    f"'not measured': the entries hold no measurement for that check (e.g. made before it existed)."
)


def _health_table(health: dict[str, dict]) -> Table:
    rows = []
    for method, h in health.items():
        seeds = list(h.get("seeds", {}).values())
        for i, check in enumerate(seeds[0] if seeds else []):
            per_seed = [s[i] for s in seeds if i < len(s)]
            values = [c["value"] for c in per_seed if c.get("value") is not None]
            bars = [c["bar"] for c in per_seed if c.get("bar") is not None]
            outcomes = [c.get("passed") for c in per_seed]
            measured = [o for o in outcomes if o is not None]
            if not measured:
                result = "not measured"
            elif all(measured):
                result = "pass" + (
                    f" ({len(measured)} of {len(outcomes)} seeds measured)" if len(measured) < len(outcomes) else ""
                )
            else:
                failed = sum(not o for o in measured)
                result = "FAIL" + (f" ({failed} of {len(measured)} seeds)" if len(measured) > 1 else "")
            rows.append([method, check["check"], _number(values), _number(bars), result])
    return ["method", "check", "measured", "bar", "result"], rows


def _number(values: list[float]) -> str:
    if not values:
        return MISSING
    mean = float(np.mean(values))
    return f"{mean:.4g}"


def marked(results: dict) -> dict:
    """A copy of `results` in which a method that failed a health check is named "<method> †": every table, the
    chart and the sentences then mark it."""
    failed = failed_methods(results)
    if not failed:
        return results

    def rename(d: dict | None) -> dict | None:
        return None if d is None else {f"{k} {FAILED_MARK}" if k in failed else k: v for k, v in d.items()}

    out = dict(results)
    for key in ("methods", "offline_action_mse", "training"):
        if results.get(key) is not None:
            out[key] = rename(results[key])
    return out


def _value(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.3f}"
    return MISSING if value is None else str(value)


def _pretraining_tables(pretraining: dict[str, dict]) -> list[tuple[str, str, Table, str]]:
    """(stage, description, its summary's metrics as a table, its note) per stage with metrics."""
    tables = []
    for stage, entry in pretraining.items():
        summary = entry.get("summary") or {}
        metrics = summary.get("metrics") or {}
        if metrics:
            rows = [[name, _value(value)] for name, value in metrics.items()]
            tables.append((stage, entry.get("description", ""), (["quantity", "value"], rows), summary.get("note", "")))
    return tables


def _versions_table(versions: dict[str, str]) -> Table:
    return ["package", "version"], [[name, str(v)] for name, v in versions.items()]


def _comparison(summary: dict[str, dict]) -> str | None:
    """One sentence with every method's mean success, in the results' order."""
    if len(summary) < 2:
        return None
    seeds = {s["seeds"] for s in summary.values()}
    parts = [f"{method} {_pct(s['mean'], s['std'], s['seeds'])}" for method, s in summary.items()]
    if len(seeds) == 1:
        n = seeds.pop()
        where = f" over {n} seed{'s' if n != 1 else ''}"
    else:
        where = " (seeds: " + ", ".join(f"{m} {s['seeds']}" for m, s in summary.items()) + ")"
    return "Mean success: " + ", ".join(parts) + where + "."


def headline(results: dict) -> str | None:
    """One line on what the success table shows: the first method against each other one, as the
    difference of mean success, on how many tasks it is higher or lower, and how much evidence that is."""
    summary = summarize(results)
    if len(summary) < 2:
        return None
    (first, base), *others = summary.items()
    parts = []
    for name, other in others:
        shared = sorted(set(base["tasks"]) & set(other["tasks"]))
        diffs = [base["tasks"][t]["mean"] - other["tasks"][t]["mean"] for t in shared]
        higher, lower = sum(d > 0 for d in diffs), sum(d < 0 for d in diffs)
        parts.append(
            f"{first} {100 * (base['mean'] - other['mean']):+.0f} points vs {name} (higher on {higher}, "
            f"lower on {lower}, equal on {len(diffs) - higher - lower} of {len(diffs)} tasks)"
        )
    episodes = min(t["episodes"] for s in summary.values() for t in s["tasks"].values())
    seeds = min(s["seeds"] for s in summary.values())
    # a rate from n episodes has a binomial standard error of up to 50 / sqrt(n) points
    evidence = (
        f"{seeds} seed{'s' if seeds != 1 else ''}, {episodes} episodes per task and method in all: a task's rate "
        f"is known to about ±{50 / np.sqrt(episodes):.0f} points"
    )
    if seeds == 1:
        evidence += ", the spread over training seeds is not measured"
    return "What the table shows: " + "; ".join(parts) + f" ({evidence})."


# ---------------------------------------------------------------------------------------------
# Markdown


def _md_cell(text: str) -> str:
    # A literal "|" or newline would break the table.
    return str(text).replace("|", "\\|").replace("\n", " ")


def _md_table(table: Table, bold_last: bool = False) -> str:
    header, rows = table
    lines = ["| " + " | ".join(map(_md_cell, header)) + " |", "|" + "---|" * len(header)]
    for i, row in enumerate(rows):
        cells = [_md_cell(c) for c in row]
        if bold_last and i == len(rows) - 1:
            cells = [f"**{c}**" if c else c for c in cells]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def format_table(results: dict) -> str:
    """The success table in Markdown, with a caption line (seeds, episodes); also fine in a terminal."""
    return _format_table(results, summarize(results))


def _format_table(results: dict, summary: dict[str, dict]) -> str:
    if not summary:
        return "No success results yet."
    return _table_caption(results, summary) + "\n\n" + _md_table(_success_table(summary), bold_last=True)


def _method_lines(results: dict) -> list[str]:
    return [
        f"- **{method}**: {entry['description']}"
        for method, entry in results.get("methods", {}).items()
        if entry.get("description")
    ]


def _videos_by_method(results: dict) -> dict[str, list[tuple[str, str]]]:
    """method -> [(seed, relative path)], in seed order."""
    return {
        method: [
            (seed, v)
            for seed, seed_result in (entry.get("seeds") or {}).items()
            for v in seed_result.get("videos") or []
        ]
        for method, entry in results.get("methods", {}).items()
    }


def _md_videos(results: dict) -> list[str]:
    lines = []
    for method, videos in _videos_by_method(results).items():
        by_seed: dict[str, list[str]] = {}
        for seed, path in videos:
            by_seed.setdefault(seed, []).append(f"[{Path(path).name}](<{path}>)")
        lines += [f"- **{method}** seed {seed}: " + ", ".join(links) for seed, links in by_seed.items()]
    return lines


def _markdown(results: dict, summary: dict[str, dict]) -> str:
    parts = [f"# Benchmark report: {results.get('name', '')}", ""]
    if results.get("command"):
        parts += [f"Command: `{results['command']}`  "]
    parts += [f"Date: {results.get('date', MISSING)}", "", "## Success rate", "", _format_table(results, summary), ""]
    parts += _method_lines(results) + [""]
    if sentence := _comparison(summary):
        parts += [sentence, ""]
    if line := headline(results):
        parts += [line, ""]
    parts += ["![success](success.png)", ""]
    if results.get("track_prediction"):
        parts += ["## Track prediction", "", "Pixel errors of predicted tracks against the stay-still baseline.", ""]
        parts += [_md_table(_track_table(results["track_prediction"])), ""]
    if results.get("offline_action_mse"):
        parts += ["## Held-out action error", "", OFFLINE_TEXT, ""]
        parts += [_md_table(_offline_table(results["offline_action_mse"], set(_all_tasks(summary)))), ""]
    if results.get("health"):
        parts += ["## Baseline health", "", HEALTH_TEXT, "", _md_table(_health_table(results["health"])), ""]
    if results.get("training"):
        parts += ["## Training", "", TRAINING_TEXT, "", _md_table(_training_table(results["training"])), ""]
        parts += ["![training curves](training.png)", ""] if _has_curves(results) else []
    if tables := _pretraining_tables(results.get("pretraining") or {}):
        parts += ["## Pre-training stages", "", PRETRAINING_TEXT, ""]
        for stage, description, table, note in tables:
            parts += [f"**{stage}**: {description}", "", _md_table(table), ""] + ([note, ""] if note else [])
    if videos := _md_videos(results):
        parts += ["## Videos", ""] + videos + [""]
    for figure in results.get("figures") or []:  # e.g. the cross-embodiment attention maps
        parts += [f"## {figure['title']}", "", figure["caption"], "", f"![{figure['title']}](<{figure['path']}>)", ""]
    if results.get("notes"):
        parts += ["## Notes", ""] + [f"- {note}" for note in results["notes"]] + [""]
    if results.get("stages"):
        parts += ["## Stage wall time", "", _md_table(_stage_table(results["stages"]), bold_last=True), ""]
    if results.get("config") is not None:
        parts += ["## Configuration", "", "```json", json.dumps(results["config"], indent=2, default=str), "```", ""]
    if results.get("versions"):
        parts += ["## Versions", "", _md_table(_versions_table(results["versions"])), ""]
    return "\n".join(parts)


# ---------------------------------------------------------------------------------------------
# Chart


def _has_curves(results: dict) -> bool:
    return any(t.get("validations") for seeds in (results.get("training") or {}).values() for t in seeds.values())


def success_chart_png(results: dict) -> bytes:
    """Grouped bars of success per task and method (std over seeds as error bars), plus the average."""
    return _chart_png(summarize(results))


def _chart_png(summary: dict[str, dict]) -> bytes:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    tasks = _all_tasks(summary)
    groups = [*tasks, "average"]
    n = max(len(summary), 1)
    width = 0.8 / n
    # A bare Figure on an Agg canvas: no pyplot state, so no figure is left open afterwards.
    fig = Figure(figsize=(max(6.0, 1.5 + len(groups) * (0.25 * n + 0.35)), 4.5))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    for i, (method, s) in enumerate(summary.items()):
        stats = [s["tasks"].get(t) for t in tasks] + [s]
        xs = [g + (i - (n - 1) / 2) * width for g, st in enumerate(stats) if st]
        means = [100 * st["mean"] for st in stats if st]
        stds = [100 * st["std"] for st in stats if st]
        ax.bar(xs, means, width, yerr=stds, capsize=2, label=method, error_kw={"linewidth": 0.8})
    ax.axvline(len(tasks) - 0.5, color="0.6", linestyle=":", linewidth=1)  # sets "average" apart
    ax.set_xticks(range(len(groups)), groups, rotation=35, ha="right", rotation_mode="anchor")
    ax.set_xlim(-0.6, len(groups) - 0.4)
    ax.set_ylim(0, 100)
    ax.set_ylabel("success rate (%)")
    ax.grid(axis="y", alpha=0.3)
    ax.set_axisbelow(True)
    if summary:
        ax.legend(loc="upper left", bbox_to_anchor=(1.0, 1.0), frameon=False)
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=120, bbox_inches="tight")
    return buffer.getvalue()


# ---------------------------------------------------------------------------------------------
# HTML

_CSS = """
body { font-family: system-ui, -apple-system, "Segoe UI", sans-serif; max-width: 1100px; margin: 2em auto;
       padding: 0 1em; color: #222; line-height: 1.4; }
h1 { font-size: 1.6em; } h2 { font-size: 1.25em; margin-top: 1.8em; border-bottom: 1px solid #ddd; }
table { border-collapse: collapse; margin: 0.6em 0; font-variant-numeric: tabular-nums; }
th, td { border: 1px solid #ccc; padding: 0.25em 0.7em; text-align: right; }
th:first-child, td:first-child { text-align: left; }
th { background: #f3f3f3; } tr.total td { font-weight: bold; background: #fafafa; }
code, pre { background: #f5f5f5; border-radius: 3px; } pre { padding: 0.8em; overflow-x: auto; }
img.chart { max-width: 100%; }
.videos { display: flex; flex-wrap: wrap; gap: 1em; }
figure { margin: 0; } video { width: 256px; image-rendering: pixelated; } figcaption { font-size: 0.85em; }
"""


def _esc(text: Any) -> str:
    return html.escape(str(text))


def _html_table(table: Table, bold_last: bool = False) -> str:
    header, rows = table
    lines = ["<table>", "<tr>" + "".join(f"<th>{_esc(h)}</th>" for h in header) + "</tr>"]
    for i, row in enumerate(rows):
        attr = ' class="total"' if bold_last and i == len(rows) - 1 else ""
        lines.append(f"<tr{attr}>" + "".join(f"<td>{_esc(c)}</td>" for c in row) + "</tr>")
    lines.append("</table>")
    return "\n".join(lines)


def _pick_videos(results: dict, run_dir: Path, max_videos: int) -> list[tuple[str, Path]]:
    """Up to `max_videos` existing videos, round-robin over methods so that each one is shown."""
    queues = {m: [run_dir / path for _, path in videos] for m, videos in _videos_by_method(results).items()}
    queues = {m: [p for p in paths if p.is_file()] for m, paths in queues.items()}
    picked: list[tuple[str, Path]] = []
    while len(picked) < max_videos and any(queues.values()):
        for method, paths in queues.items():
            if paths and len(picked) < max_videos:
                picked.append((method, paths.pop(0)))
    return picked


def _html_videos(results: dict, run_dir: Path, max_videos: int) -> list[str]:
    picked = _pick_videos(results, run_dir, max_videos)
    if not picked:
        return []
    parts = ["<h2>Videos</h2>", '<div class="videos">']
    for method, path in picked:
        data = base64.b64encode(path.read_bytes()).decode("ascii")
        parts.append(
            f'<figure><video controls loop muted src="data:video/mp4;base64,{data}"></video>'
            f"<figcaption>{_esc(method)}: {_esc(path.name)}</figcaption></figure>"
        )
    parts.append("</div>")
    total = sum(len(v) for v in _videos_by_method(results).values())
    if total > len(picked):
        parts.append(f"<p>{len(picked)} of {total} videos embedded; all are listed in report.md.</p>")
    return parts


def _html_figures(results: dict, run_dir: Path) -> list[str]:
    """results["figures"]: [{"title", "caption", "path"}] PNGs (paths relative to the report), embedded."""
    parts = []
    for figure in results.get("figures") or []:
        path = run_dir / figure["path"]
        parts += [f"<h2>{_esc(figure['title'])}</h2>", f"<p>{_esc(figure['caption'])}</p>"]
        if path.is_file():
            data = base64.b64encode(path.read_bytes()).decode("ascii")
            parts.append(f'<img class="chart" alt="{_esc(figure["title"])}" src="data:image/png;base64,{data}">')
        else:
            parts.append(f"<p>{_esc(figure['path'])} is missing.</p>")
    return parts


def _html(results: dict, summary: dict[str, dict], chart: bytes, run_dir: Path, max_videos: int) -> str:
    title = f"Benchmark report: {results.get('name', '')}"
    parts = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        f"<title>{_esc(title)}</title><style>{_CSS}</style></head><body>",
        f"<h1>{_esc(title)}</h1>",
        f"<p>Command: <code>{_esc(results.get('command', ''))}</code><br>Date: {_esc(results.get('date', MISSING))}</p>",
        "<h2>Success rate</h2>",
    ]
    if summary:
        parts += [f"<p>{_esc(_table_caption(results, summary))}</p>", _html_table(_success_table(summary), True)]
    else:
        parts.append("<p>No success results yet.</p>")
    descriptions = [(m, e["description"]) for m, e in results.get("methods", {}).items() if e.get("description")]
    if descriptions:
        parts += ["<ul>"] + [f"<li><b>{_esc(m)}</b>: {_esc(d)}</li>" for m, d in descriptions] + ["</ul>"]
    if sentence := _comparison(summary):
        parts.append(f"<p>{_esc(sentence)}</p>")
    if line := headline(results):
        parts.append(f"<p>{_esc(line)}</p>")
    parts.append(f'<img class="chart" alt="success" src="data:image/png;base64,{base64.b64encode(chart).decode()}">')
    if results.get("track_prediction"):
        parts += [
            "<h2>Track prediction</h2>",
            "<p>Pixel errors of predicted tracks against the stay-still baseline.</p>",
        ]
        parts.append(_html_table(_track_table(results["track_prediction"])))
    if results.get("offline_action_mse"):
        parts += ["<h2>Held-out action error</h2>", f"<p>{_esc(OFFLINE_TEXT)}</p>"]
        parts.append(_html_table(_offline_table(results["offline_action_mse"], set(_all_tasks(summary)))))
    if results.get("health"):
        parts += [
            "<h2>Baseline health</h2>",
            f"<p>{_esc(HEALTH_TEXT)}</p>",
            _html_table(_health_table(results["health"])),
        ]
    if results.get("training"):
        parts += [
            "<h2>Training</h2>",
            f"<p>{_esc(TRAINING_TEXT)}</p>",
            _html_table(_training_table(results["training"])),
        ]
        if curves := training_curves_png(results["training"]):
            data = base64.b64encode(curves).decode("ascii")
            parts.append(f'<img class="chart" alt="training curves" src="data:image/png;base64,{data}">')
    if tables := _pretraining_tables(results.get("pretraining") or {}):
        parts += ["<h2>Pre-training stages</h2>", f"<p>{_esc(PRETRAINING_TEXT)}</p>"]
        for stage, description, table, note in tables:
            parts += [f"<p><b>{_esc(stage)}</b>: {_esc(description)}</p>", _html_table(table)]
            parts += [f"<p>{_esc(note)}</p>"] if note else []
    parts += _html_videos(results, run_dir, max_videos)
    parts += _html_figures(results, run_dir)
    if results.get("notes"):
        parts += ["<h2>Notes</h2>", "<ul>"] + [f"<li>{_esc(n)}</li>" for n in results["notes"]] + ["</ul>"]
    if results.get("stages"):
        parts += ["<h2>Stage wall time</h2>", _html_table(_stage_table(results["stages"]), True)]
    if results.get("config") is not None:
        parts += ["<h2>Configuration</h2>", f"<pre>{_esc(json.dumps(results['config'], indent=2, default=str))}</pre>"]
    if results.get("versions"):
        parts += ["<h2>Versions</h2>", _html_table(_versions_table(results["versions"]))]
    parts.append("</body></html>")
    return "\n".join(parts) + "\n"


# ---------------------------------------------------------------------------------------------
# Files


def write_report(results: dict, run_dir: str | Path, max_videos: int = 6) -> tuple[Path, Path]:
    """Write run_dir/report.md, run_dir/report.html (self-contained) and run_dir/success.png."""
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    results = marked(results)  # a failed health check marks its method everywhere
    summary = summarize(results)  # first, so bad counts fail before any file is written
    chart = _chart_png(summary)
    write_bytes_atomic(run_dir / "success.png", chart)
    if curves := training_curves_png(results.get("training") or {}):
        write_bytes_atomic(run_dir / "training.png", curves)
    md = write_text_atomic(run_dir / "report.md", _markdown(results, summary))
    page = write_text_atomic(run_dir / "report.html", _html(results, summary, chart, run_dir, max_videos))
    return md, page
