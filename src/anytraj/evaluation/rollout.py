"""Closed-loop evaluation of any policy in the env it was trained for (`anytraj eval`).

The env comes from the factory (`anytraj.envs.make`) by the `env_args` the policy's checkpoint
recorded from its dataset. Every (task, episode) gets fresh seeded object and goal positions
from the evaluation seed stream, which never produces a collection seed, so no evaluation scene
was seen in training. An episode succeeds when the env's `info["success"]` is true at any step
within the horizon (default 200 steps: over twice the mean expert length of the slowest MT10 task,
peg-insert-side at 122, and far cheaper on a CPU than Meta-World's 500).
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from anytraj.atomic import write_json_atomic
from anytraj.envs.collect import EVAL_STREAM, episode_seed
from anytraj.workers import WorkerCache, check_backend, map_unordered

DEFAULT_HORIZON = 200


@dataclass
class EvalConfig:
    tasks: list[str]
    episodes: int = 20
    seed: int = 0
    horizon: int = DEFAULT_HORIZON
    videos: int = 0  # rollout videos saved per task (the first K episodes), with predicted tracks

    def __post_init__(self) -> None:
        """Checked here, so a bad configuration fails before any policy is loaded or file written."""
        if isinstance(self.tasks, str) or not isinstance(self.tasks, list | tuple) or not self.tasks:
            raise ValueError(f"EvalConfig.tasks must be a non-empty list of task names, got {self.tasks!r}")
        twice = sorted({t for t in self.tasks if list(self.tasks).count(t) > 1})
        if twice:
            raise ValueError(f"EvalConfig.tasks names {twice} more than once")
        for name, low in (("episodes", 1), ("horizon", 1), ("seed", 0), ("videos", 0)):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < low:
                raise ValueError(f"EvalConfig.{name} must be an integer >= {low}, got {value!r}")


# A worker's loaded policies and simulators, reused by its next units: two policies (a Ray worker may
# interleave two evaluations' units), and each task's env for the env settings a policy asks for.
_POLICIES = WorkerCache(size=2)
_ENVS = WorkerCache(size=16, close=lambda env: env.close())


def _checkpoint_stamp(path: str) -> tuple[int, ...]:
    """Changes when the checkpoint at `path` is saved again: a Ray worker outlives one evaluation, and
    must not roll out a policy it cached before the folder was rewritten."""
    files = [Path(path) / name for name in ("config.json", "model.safetensors")]  # what load_policy reads
    return tuple(f.stat().st_mtime_ns if f.exists() else -1 for f in files)


def _policy(path: str):
    from anytraj.policies import load_policy

    return _POLICIES.get((path, _checkpoint_stamp(path)), lambda: load_policy(path))


def _env(policy, task: str, horizon: int):
    """The env the policy's dataset was collected in (its image size, cameras), with only the policy's views."""
    from anytraj.envs import env_name_of, make

    env_args = policy.meta["env"]
    env_kwargs = dict(env_args.get("env_kwargs", {}))
    env_kwargs["views"] = {v: env_kwargs.get("views", {}).get(v, v) for v in policy.views}
    env_kwargs["max_steps"] = max(horizon, 1)
    name = env_name_of(env_args)
    key = (name, task, json.dumps(env_kwargs, sort_keys=True, default=str))
    return _ENVS.get(key, lambda: make(name, task, **env_kwargs))


def _init_worker() -> None:
    """Evaluation worker processes: one torch thread each (one process per core; threads would only fight)."""
    import torch

    torch.set_num_threads(1)


def rollout(policy, env, seed: int, horizon: int, record: bool = False) -> tuple[bool, int, list[np.ndarray]]:
    """One closed-loop episode: (success, steps, frames if `record`: each step's `Policy.video_frame`, e.g. the
    policy's predicted tracks drawn on the first view)."""
    policy.reset(env.instruction)
    obs, _ = env.reset(seed=seed)
    frames = []
    for step in range(horizon):
        action = policy.select_action(obs)
        if record:
            frames.append(policy.video_frame(obs[f"{policy.views[0]}_rgb"]))
        obs, _, terminated, truncated, info = env.step(action)
        if info["success"]:
            return True, step + 1, frames
        if terminated or truncated:
            break
    return False, horizon, frames


def _eval_unit(policy_path: str, task: str, episode: int, cfg_dict: dict, video_dir: str | None) -> dict:
    from anytraj.viz.tracks import write_video

    cfg = EvalConfig(**cfg_dict)
    policy = _policy(policy_path)
    env = _env(policy, task, cfg.horizon)
    seed = episode_seed(cfg.seed, task, episode, 0, stream=EVAL_STREAM, env_name=env.env_name)
    record = video_dir is not None and episode < cfg.videos
    start = time.perf_counter()
    success, steps, frames = rollout(policy, env, seed, cfg.horizon, record)
    video = None
    if record and frames:
        video = str(
            write_video(
                np.stack(frames), Path(video_dir) / f"{task}_ep{episode:02d}_{'success' if success else 'fail'}.mp4"
            )
        )
    return {
        "task": task,
        "episode": episode,
        "seed": seed,
        "success": success,
        "steps": steps,
        "seconds": time.perf_counter() - start,
        "video": video,
    }


def evaluate(
    policy_path: str | Path,
    cfg: EvalConfig,
    workers: int = 1,
    video_dir: str | Path | None = None,
    progress: bool = True,
    backend: str = "local",
    ray_address: str | None = None,
) -> dict:
    """Roll out every task `cfg.episodes` times, on `workers` local processes or Ray tasks (`backend`, see
    `anytraj.workers.map_unordered`; the same results either way); per-task and mean success as a JSON-ready dict."""
    from anytraj.training.rng import torch_threads

    check_backend(backend, workers, ray_address)
    policy_path = str(Path(policy_path).resolve())
    # Loaded here first, so that a broken checkpoint fails early, in this process; the units that run here
    # (workers=1) reuse it, and it is dropped with their envs at the end.
    _POLICIES.clear()
    meta = _policy(policy_path).meta
    trained_views = meta["views"]
    units = [(t, e) for t in cfg.tasks for e in range(cfg.episodes)]
    cfg_dict = asdict(cfg)
    vdir = str(Path(video_dir).resolve()) if video_dir and cfg.videos > 0 else None  # absolute: for Ray workers
    if vdir:
        os.makedirs(vdir, exist_ok=True)
    results = []
    bar = tqdm(total=len(units), desc="eval", unit="ep", disable=not progress)
    start = time.perf_counter()
    # In this process, on spawned workers or as Ray tasks (none outlives this one), with one torch thread
    # in each (the same numbers everywhere); this process's own thread count is restored after.
    jobs = [(policy_path, t, e, cfg_dict, vdir) for t, e in units]
    try:
        with torch_threads(1):
            for result in map_unordered(
                _eval_unit, jobs, workers=workers, backend=backend, initializer=_init_worker, ray_address=ray_address
            ):
                results.append(result)
                bar.update(1)
                bar.set_postfix(success=f"{np.mean([r['success'] for r in results]):.2f}")
    finally:
        _POLICIES.clear()
        _ENVS.clear()
    bar.close()
    results.sort(key=lambda r: (cfg.tasks.index(r["task"]), r["episode"]))
    tasks = {}
    for task in cfg.tasks:
        mine = [r for r in results if r["task"] == task]
        successes = sum(r["success"] for r in mine)
        tasks[task] = {"episodes": len(mine), "successes": int(successes), "success_rate": successes / len(mine)}
    return {
        "policy": policy_path,
        "method": meta["policy"],
        "views": trained_views,
        "config": cfg_dict,
        "tasks": tasks,
        "mean_success": float(np.mean([v["success_rate"] for v in tasks.values()])),
        "episodes": results,
        "seconds": time.perf_counter() - start,
    }


def format_results(result: dict) -> str:
    lines = [f"{'task':24s} {'success':>8s} {'episodes':>9s}"]
    for task, r in result["tasks"].items():
        lines.append(f"{task:24s} {r['success_rate']:8.0%} {r['episodes']:9d}")
    lines.append(f"{'mean':24s} {result['mean_success']:8.0%}")
    return "\n".join(lines)


def write_results(result: dict, path: str | Path) -> Path:
    return write_json_atomic(path, result)
