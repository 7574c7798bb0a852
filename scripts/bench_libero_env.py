"""Measure the LIBERO env here and write docs/benchmarks/libero_env.md.

    .venv/bin/python scripts/bench_libero_env.py [--steps 100] [--out docs/benchmarks/libero_env.md]

Per suite (its first task): env creation (the first includes importing LIBERO), a reset (LIBERO's
reset + initial state + 5 settling steps), render-only and step+render rates with both 128 px views;
then what a full evaluation of each suite costs at that rate (tasks x 50 initial states x the suite's
step budget), environment only.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from datetime import date
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from anytraj.atomic import write_text_atomic
from anytraj.envs import make, resolve_tasks
from anytraj.envs.libero.env import SUITE_MAX_STEPS


def measure(task: str, steps: int) -> dict[str, float]:
    start = time.perf_counter()
    env = make("libero", task)
    created = time.perf_counter() - start
    start = time.perf_counter()
    env.reset(seed=0)
    reset = time.perf_counter() - start
    start = time.perf_counter()
    for _ in range(steps):
        for view in env.views:
            env.render(view)
    render_only = steps / (time.perf_counter() - start)
    rng = np.random.default_rng(0)
    start = time.perf_counter()
    for _ in range(steps):
        env.step(rng.uniform(-0.3, 0.3, 7).astype(np.float32))
    step_render = steps / (time.perf_counter() - start)
    env.close()
    return {"created": created, "reset": reset, "render_only": render_only, "step_render": step_render}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--out", type=Path, default=Path("docs/benchmarks/libero_env.md"))
    args = parser.parse_args()
    rows = []
    for suite in ("libero_spatial", "libero_object", "libero_goal", "libero_10", "libero_90"):
        tasks = resolve_tasks(suite, env_name="libero")
        m = measure(tasks[0], args.steps)
        steps = len(tasks) * 50 * SUITE_MAX_STEPS[suite]
        hours = steps / m["step_render"] / 3600
        rows.append(f"| {suite} | {tasks[0]} | {m['created']:.1f} | {m['reset']:.2f} | {m['render_only']:.0f} | "
                    f"{m['step_render']:.1f} | {len(tasks)} x 50 x {SUITE_MAX_STEPS[suite]} = {steps:,} | {hours:.1f} |")  # fmt: skip
        print(rows[-1], flush=True)
    load = os.getloadavg()[0]
    text = (
        f"""# The LIBERO env: creation, reset, steps per second, and what an evaluation costs

Command: `.venv/bin/python scripts/bench_libero_env.py --steps {args.steps}`
Date: {date.today().isoformat()}
Machine: {platform.machine()}, {os.cpu_count()} cores, load average (1 min) at the end: {load:.2f}
LIBERO: hf-libero 0.1.4 on robosuite 1.4.1, MuJoCo rendering through anytraj's MujocoViews (EGL, CPU)

Per suite, its first task. *created*: `make("libero", task)` in seconds (the first row includes importing
LIBERO, ~6 s); *reset*: LIBERO's reset, the official initial state and 5 settling steps; *render*:
both 128 px views rendered, frames/s of the pair; *step*: one control step (20 Hz, 25 physics steps) plus
both views and the observation, steps/s. *Full evaluation*: every task from its 50 official initial
states for the suite's whole step budget (an upper bound: a success ends an episode early), at the
measured step rate, environment only (the policy's own cost comes on top: `docs/benchmarks/policy.md`).

| suite | task | created (s) | reset (s) | render (pairs/s) | step (steps/s) | steps in a full evaluation | full evaluation, 1 process (h) |
|---|---|---:|---:|---:|---:|---|---:|
"""
        + "\n".join(rows)
        + """

The evaluation parallelises over processes (`--workers`): on this 2-core machine two workers about halve
it. The paper's protocol (5 suites, 3 seeds, ATM and BC) is therefore a GPU-cluster job: with a step
rate like the one above, the environment alone needs the hours in the last column per suite, seed and
method, on one core; the reference implementation runs its evaluation environments in parallel
subprocesses for the same reason.
"""
    )
    write_text_atomic(args.out, text)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
