"""Closed-loop evaluation of any policy in the env it was trained for (`anytraj eval`).

The env comes from the factory (`anytraj.envs.make`) by the `env_args` the policy's checkpoint
recorded from its dataset. Every (task, episode) gets fresh seeded object and goal positions
from the evaluation seed stream, which never produces a collection seed, so no evaluation scene
was seen in training. An episode succeeds when the env's `info["success"]` is true at any step
within the horizon (default 200 steps: over twice the mean expert length of the slowest MT10 task,
peg-insert-side at 122, and far cheaper on a CPU than Meta-World's 500).
"""

from __future__ import annotations

import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from anytraj.atomic import write_json_atomic
from anytraj.envs.collect import EVAL_STREAM, episode_seed
from anytraj.workers import check_backend, map_unordered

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


_POLICIES: dict = {}
_ENVS: dict = {}


def _checkpoint_stamp(path: str) -> tuple[int, ...]:
    """Changes when the checkpoint at `path` is saved again: a Ray worker outlives one evaluation, and
    must not roll out a policy it cached before the folder was rewritten."""
    files = [Path(path) / name for name in ("config.json", "model.safetensors")]  # what load_policy reads
    return tuple(f.stat().st_mtime_ns if f.exists() else -1 for f in files)


def _policy(path: str):
    from anytraj.policies import load_policy

    stamp = _checkpoint_stamp(path)
    if _POLICIES.get(path, (None,))[0] != stamp:
        _POLICIES[path] = (stamp, load_policy(path))
    return _POLICIES[path][1]


def _init_worker() -> None:
    """Evaluation worker processes: one torch thread each (one process per core; threads would only fight)."""
    import torch

    torch.set_num_threads(1)


def rollout(policy, env, seed: int, horizon: int, record: bool = False) -> tuple[bool, int, list[np.ndarray]]:
    """One closed-loop episode: (success, steps, frames if `record`, with the policy's predicted tracks
    drawn on when it shows any)."""
    policy.reset(env.instruction)
    obs, _ = env.reset(seed=seed)
    frames = []
    for step in range(horizon):
        action = policy.select_action(obs)
        if record:
            frames.append(video_frame(obs[f"{policy.views[0]}_rgb"], policy.extras()))
        obs, _, terminated, truncated, info = env.step(action)
        if info["success"]:
            return True, step + 1, frames
        if terminated or truncated:
            break
    return False, horizon, frames


def video_frame(image: np.ndarray, extras: dict[str, np.ndarray]) -> np.ndarray:
    """A rollout video frame: the first view (H, W, 3) upscaled 4x, with what the policy shows of its
    next step (`Policy.extras()`): predicted tracks drawn on it, or a generated plan beside it."""
    frame = _frame(image, extras.get("tracks"))
    if "plan" in extras and "goal" in extras:
        frame = _with_plan(frame, extras["plan"], extras["goal"], extras.get("goal_index"))
    return frame


def _frame(image: np.ndarray, tracks: np.ndarray | None) -> np.ndarray:
    """A video frame of the first view; with tracks (V, K, horizon, 2), the first view's grid points
    and their predicted future drawn on an upscaled copy."""
    from anytraj.viz.tracks import overlay_tracks

    if tracks is None:
        return np.ascontiguousarray(image.repeat(4, axis=0).repeat(4, axis=1))  # the same 4x upscale
    future = tracks[0].transpose(1, 0, 2)  # (horizon, K, 2)
    canvas = overlay_tracks(image[None], future[:1], np.ones((1, future.shape[1]), bool), tail=0)[0]
    _draw_future(canvas, tracks[0])
    return canvas


def _with_plan(frame: np.ndarray, plan: np.ndarray, goal: np.ndarray, goal_index: np.ndarray | None) -> np.ndarray:
    """The frame (S, S, 3) beside the sub-goal it follows (S, S, 3), above a strip of the generated plan
    (N, s, s, 3) with the followed frame outlined when it has more than one: (S + 2 S // N, 2 S, 3)."""
    import cv2

    size = frame.shape[0]
    goal_big = cv2.resize(np.ascontiguousarray(goal), (size, size), interpolation=cv2.INTER_NEAREST)
    cv2.putText(goal_big, "sub-goal", (8, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (255, 255, 255), 2, cv2.LINE_AA)
    top = np.concatenate([frame, goal_big], axis=1)
    if len(plan) < 2:  # UniPi-Replan: the plan is the sub-goal
        return top
    cell = 2 * size // len(plan)
    strip = np.zeros((cell, 2 * size, 3), dtype=np.uint8)
    for i, planned in enumerate(plan):
        strip[:, i * cell : (i + 1) * cell] = cv2.resize(np.ascontiguousarray(planned), (cell, cell))
    if goal_index is not None and 0 <= int(goal_index) < len(plan):
        x = int(goal_index) * cell
        cv2.rectangle(strip, (x + 1, 1), (x + cell - 2, cell - 2), (255, 220, 0), 3)
    return np.concatenate([top, strip], axis=0)


def _draw_future(canvas: np.ndarray, tracks: np.ndarray) -> None:
    """Predicted future (K, horizon, 2) of every grid point as a polyline on an upscaled frame."""
    import cv2

    from anytraj.viz.tracks import point_colors

    size = np.array(canvas.shape[1::-1])
    for k, color in enumerate(point_colors(len(tracks))):
        cv2.polylines(
            canvas, [(tracks[k] * size).astype(np.int32)], False, tuple(int(c) for c in color), 1, cv2.LINE_AA
        )


def _eval_unit(policy_path: str, task: str, episode: int, cfg_dict: dict, video_dir: str | None) -> dict:
    from anytraj.envs import env_name_of, make
    from anytraj.viz.tracks import write_video

    cfg = EvalConfig(**cfg_dict)
    policy = _policy(policy_path)
    key = (task, policy_path, _POLICIES[policy_path][0])
    if key not in _ENVS:
        # The env the policy's dataset was collected in (its image size, cameras), only the policy's views
        env_args = policy.meta["env"]
        env_kwargs = dict(env_args.get("env_kwargs", {}))
        env_kwargs["views"] = {v: env_kwargs.get("views", {}).get(v, v) for v in policy.views}
        env_kwargs["max_steps"] = max(cfg.horizon, 1)
        _ENVS[key] = make(env_name_of(env_args), task, **env_kwargs)
    env = _ENVS[key]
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
    return {"task": task, "episode": episode, "seed": seed, "success": success, "steps": steps,
            "seconds": time.perf_counter() - start, "video": video}  # fmt: skip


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
    from anytraj.policies import load_policy
    from anytraj.training.rng import torch_threads

    check_backend(backend, workers, ray_address)
    policy_path = str(Path(policy_path).resolve())
    # Loaded afresh (a run folder may hold a newly trained policy under the same path): fails early on a
    # broken checkpoint, in this process, and replaces what an earlier evaluation cached here.
    _POLICIES[policy_path] = (_checkpoint_stamp(policy_path), load_policy(policy_path))
    for key in [k for k in _ENVS if k[1] == policy_path]:
        _ENVS.pop(key).close()
    meta = _POLICIES[policy_path][1].meta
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
    with torch_threads(1):
        for result in map_unordered(_eval_unit, jobs, workers=workers, backend=backend, initializer=_init_worker,
                                    ray_address=ray_address):  # fmt: skip
            results.append(result)
            bar.update(1)
            bar.set_postfix(success=f"{np.mean([r['success'] for r in results]):.2f}")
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
