"""`anytraj bench collect`: collection throughput against the raw render rate, same run."""

from __future__ import annotations

import os
import platform
import tempfile
import time
from datetime import date
from pathlib import Path

from anytraj.atomic import write_text_atomic
from anytraj.envs.collect import CollectConfig, collect, episode_seed
from anytraj.envs.factory import DEFAULT_ENV, env_spec, make, resolve_tasks


def _raw_rates(task: str, image_size: int, steps: int = 200, env_name: str = DEFAULT_ENV) -> dict[str, float]:
    """Render-only and step+render rates of one scene with both cameras, nothing stored."""
    env = make(env_name, task, image_size=image_size)
    seed = episode_seed(0, task, 0, env_name=env_name)
    env.reset(seed=seed)
    start = time.perf_counter()
    for _ in range(steps):
        for view in env.views:
            env.render(view)
    render_only = steps / (time.perf_counter() - start)

    # Physics + both cameras, as collection does it, but no expert, state or storage.
    env.reset(seed=seed)
    action = env.expert_action()
    start = time.perf_counter()
    done_steps = 0
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(action)
        done_steps += 1
        if terminated or truncated:
            break
    step_render = done_steps / (time.perf_counter() - start)
    env.close()
    return {"render_only": render_only, "step_render": step_render}


def bench_collect(
    tasks: list[str] | None = None,
    episodes_per_task: int = 3,
    image_size: int = 128,
    workers: int = 2,
    env_name: str = DEFAULT_ENV,
) -> dict:
    """`tasks` default to the env's default suite (Meta-World: mw3)."""
    tasks = tasks or resolve_tasks(env_spec(env_name).default_suite, env_name=env_name)
    raw = {task: _raw_rates(task, image_size, env_name=env_name) for task in tasks}
    rates = {}
    for n_workers in sorted({1, workers}):
        with tempfile.TemporaryDirectory() as tmp:
            cfg = CollectConfig(
                tasks=tasks,
                episodes_per_task=episodes_per_task,
                labeled_per_task=1,
                image_size=image_size,
                env_name=env_name,
            )
            report = collect(Path(tmp) / "bench.h5", cfg, workers=n_workers, progress=False)
            rates[n_workers] = {
                "steps": report.env_steps,
                "seconds": report.seconds,
                "steps_per_s": report.steps_per_second,
                # per process: the rollout loop alone (expert, 2 cameras, state, poses), no start-up or writing
                "rollout_steps_per_s": report.env_steps / report.rollout_seconds,
            }
    return {
        "env_name": env_name,
        "tasks": tasks,
        "episodes_per_task": episodes_per_task,
        "image_size": image_size,
        "raw": raw,
        "collect": rates,
        "machine": f"{platform.processor() or platform.machine()}, {_cpu_count()} cores",
    }


def _cpu_count() -> int:
    import os

    return os.cpu_count() or 1


def write_collect_report(result: dict, out: Path, command: str) -> str:
    raw_render = sum(r["render_only"] for r in result["raw"].values()) / len(result["raw"])
    raw_step = sum(r["step_render"] for r in result["raw"].values()) / len(result["raw"])
    single = result["collect"][1]["steps_per_s"]
    lines = [
        "# Collection throughput",
        "",
        f"Command: `{command}`  ",
        f"Date: {date.today().isoformat()}  ",
        f"Load average (1 min) when the report was written: {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores "
        "(other jobs on the machine slow the throughput numbers).  ",
        f"Machine: {result['machine']}; MuJoCo rendering headless, 2 cameras at {result['image_size']} px, "
        "shadows/reflections/anti-aliasing off.  ",
        f"Tasks: {', '.join(result['tasks'])}; {result['episodes_per_task']} expert episodes per task.",
        "",
        "Raw rates, one process, same scenes, measured in the same run:",
        "",
        "| task | render only (2 cameras), frames/s | env step + 2 cameras, steps/s |",
        "|---|---:|---:|",
    ]
    for task, r in result["raw"].items():
        lines.append(f"| {task} | {r['render_only']:.1f} | {r['step_render']:.1f} |")
    lines.append(f"| **mean** | **{raw_render:.1f}** | **{raw_step:.1f}** |")
    lines += [
        "",
        "Collection (expert + both views + proprio + full MuJoCo state + camera poses, gzip HDF5, merge):",
        "",
        "| workers | env steps | wall seconds | end-to-end steps/s | vs env step + render (1 process) | rollout loop steps/s per process | vs env step + render |",
        "|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for n, c in sorted(result["collect"].items()):
        lines.append(
            f"| {n} | {c['steps']} | {c['seconds']:.1f} | {c['steps_per_s']:.1f} | {c['steps_per_s'] / raw_step:.0%} | "
            f"{c['rollout_steps_per_s']:.1f} | {c['rollout_steps_per_s'] / raw_step:.0%} |"
        )
    loop = result["collect"][1]["rollout_steps_per_s"]
    lines += [
        "",
        "End-to-end includes building each task's env (about 1 s), writing the gzip HDF5 parts and merging them; "
        "the rollout loop is the per-step cost once an env exists.",
        "",
        f"Target (collection >= 80 % of the raw step+render rate, one process): rollout loop **{'met' if loop >= 0.8 * raw_step else 'NOT met'}** "
        f"({loop / raw_step:.0%}); end-to-end {'met' if single >= 0.8 * raw_step else 'NOT met'} ({single / raw_step:.0%}) at "
        f"{result['episodes_per_task']} episodes per task.",
        "",
    ]
    text = "\n".join(lines)
    write_text_atomic(out, text)
    return text
