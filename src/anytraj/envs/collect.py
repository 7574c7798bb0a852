"""Expert data collection: roll out a simulator's scripted experts into a native dataset.

Work is cut into one unit per (task, episode index). Each unit's seed depends only on the
global seed, the task and the index (never on the worker that runs it), so the dataset is the
same whatever `workers` and the backend (local processes, Ray tasks) are. Finished units are written atomically to `<out>.parts/`; an
interrupted run resumes from there, and the parts are merged into `<out>` at the end by
copying their compressed chunks (no recompression).
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import h5py
import numpy as np
from tqdm.auto import tqdm

from anytraj.atomic import atomic_file, write_json_atomic
from anytraj.data.format import Dataset, DatasetWriter, Episode
from anytraj.envs.base import SimulatorStateEnv
from anytraj.envs.factory import DEFAULT_ENV, env_spec, make
from anytraj.workers import WorkerCache, check_backend, map_unordered


class ExpertFailedError(ValueError):
    """The scripted expert failed every attempt at one (task, episode): most often a horizon
    (`max_steps`) too short for the task. A ValueError, so the CLI prints it as one line."""


COLLECT_STREAM = 0  # seed streams: collection and evaluation never share an episode seed
EVAL_STREAM = 1


@dataclass
class CollectConfig:
    """Everything that determines a collected dataset (saved next to it)."""

    tasks: list[str]
    episodes_per_task: int = 60
    labeled_per_task: int = 10  # the first N episodes of each task keep actions for training
    valid_fraction: float = 0.1  # of each task's action-free episodes, held out as `valid`
    image_size: int = 128
    seed: int = 0
    max_steps: int = 500  # episode horizon (Meta-World's: 500)
    steps_after_success: int = 5  # keep a few frames of the solved scene
    max_attempts: int = 20  # fresh seeds tried per episode before giving up
    env_name: str = DEFAULT_ENV  # the registered simulator (see `anytraj.envs.available_envs`)

    def __post_init__(self) -> None:
        """Every field is checked here, so a bad configuration fails before anything is written."""
        spec = env_spec(self.env_name)  # an unknown simulator fails here, naming the known ones
        if isinstance(self.tasks, str) or not isinstance(self.tasks, list | tuple) or not self.tasks:
            raise ValueError(f"tasks must be a non-empty list of task names, got {self.tasks!r}")
        unknown = [t for t in self.tasks if not isinstance(t, str) or t not in spec.instructions]
        if unknown:
            raise ValueError(f"unknown {spec.display_name} task(s) {unknown} (see `anytraj tasks`)")
        twice = sorted({t for t in self.tasks if self.tasks.count(t) > 1})
        if twice:
            raise ValueError(f"tasks name {twice} more than once")
        minimum = {
            "episodes_per_task": 1,
            "labeled_per_task": 0,
            "image_size": 1,
            "seed": 0,
            "max_steps": 1,
            "steps_after_success": 0,
            "max_attempts": 1,
        }
        for name, low in minimum.items():
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < low:
                raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
        if not 0 <= self.labeled_per_task <= self.episodes_per_task:
            raise ValueError(
                f"labeled_per_task must be in [0, episodes_per_task={self.episodes_per_task}], "
                f"got {self.labeled_per_task}"
            )
        if not isinstance(self.valid_fraction, int | float) or not 0.0 <= self.valid_fraction < 1.0:
            raise ValueError(f"valid_fraction must be in [0, 1), got {self.valid_fraction}")


@dataclass
class CollectReport:
    out: str
    episodes: int
    failed_attempts: int  # expert rollouts that did not succeed and were retried with a new seed
    failed_by_task: dict[str, int] = field(default_factory=dict)
    env_steps: int = 0
    rollout_seconds: float = 0.0  # summed over workers: time inside expert rollouts (no env start-up, no writing)
    seconds: float = 0.0
    resumed_units: int = 0

    @property
    def steps_per_second(self) -> float:
        return self.env_steps / self.seconds if self.seconds > 0 else float("nan")


def episode_seed(
    seed: int,
    task: str,
    episode: int,
    attempt: int = 0,
    stream: int = COLLECT_STREAM,
    env_name: str = DEFAULT_ENV,
) -> int:
    """A well-mixed 31-bit seed for one episode attempt. It depends on the task only through the
    env's stable task index, so a task gets the same episodes whichever suite it is in.

    A simulator with official fixed initial states (LIBERO: 50 per task) evaluates episode e from
    its initial state e: its evaluation seed is the episode index (its `reset(seed)` picks state
    seed mod N), the same for every evaluation seed."""
    spec = env_spec(env_name)
    if stream == EVAL_STREAM and spec.fixed_initial_states:
        return int(episode)
    entropy = [seed, stream, spec.task_index(task), episode, attempt]
    return int(np.random.SeedSequence(entropy).generate_state(1)[0] % (2**31 - 1))


def rollout_expert(env: SimulatorStateEnv, seed: int, max_steps: int, steps_after_success: int) -> tuple[Episode, bool]:
    """One expert episode from `env.reset(seed=seed)`. Frame t holds the observation the action
    at t was chosen from, and the simulator state and camera poses of that frame."""
    obs, _ = env.reset(seed=seed)
    frames: dict[str, list[np.ndarray]] = {k: [] for k in obs}
    actions, states = [], []
    extrinsics: dict[str, list[np.ndarray]] = {v: [] for v in env.views}
    success_at = None
    for t in range(max_steps):
        for key, value in obs.items():
            frames[key].append(value)
        states.append(env.get_state())
        for view in env.views:
            extrinsics[view].append(env.camera_extrinsics(view))
        action = env.expert_action()
        actions.append(action)
        obs, _, terminated, truncated, info = env.step(action)
        if info["success"] and success_at is None:
            success_at = t
        if success_at is not None and t >= success_at + steps_after_success:
            break
        if terminated or truncated:
            break
    scene_arrays, scene_attrs = env.scene()
    sim = {f"scene/{k}": v for k, v in scene_arrays.items()}
    for view in env.views:
        sim[f"{view}/intrinsics"] = env.camera_intrinsics(view)  # (3, 3)
        sim[f"{view}/extrinsics"] = np.stack(extrinsics[view])  # (T, 4, 4) camera-to-world
    scene_attrs["success_step"] = -1 if success_at is None else success_at
    episode = Episode(
        obs={k: np.stack(v) for k, v in frames.items()},
        actions=np.stack(actions).astype(np.float32),
        instruction=env.instruction,
        task=env.task,
        seed=seed,
        success=success_at is not None,
        has_actions=True,
        states=np.stack(states),
        states_spec=scene_attrs["state_spec_name"],
        sim=sim,
        sim_attrs=scene_attrs,
    )
    return episode, success_at is not None


# -- worker side --------------------------------------------------------------------------
# A worker's simulators, one per (env, task, settings), reused by its next units; closed by `collect` at the
# end where the units ran in its own process.
_ENVS = WorkerCache(size=16, close=lambda env: env.close())


def _collect_unit(cfg_dict: dict, task: str, episode: int, part_path: str) -> dict:
    """Roll out one (task, episode) unit until the expert succeeds; write its part file
    (its env_args are the env's own, for the merge)."""
    cfg = CollectConfig(**cfg_dict)
    env = _ENVS.get(
        (cfg.env_name, task, cfg.image_size, cfg.max_steps),
        lambda: make(cfg.env_name, task, image_size=cfg.image_size, max_steps=cfg.max_steps),
    )
    steps, rollout_seconds = 0, 0.0
    for attempt in range(cfg.max_attempts):
        seed = episode_seed(cfg.seed, task, episode, attempt, env_name=cfg.env_name)
        start = time.perf_counter()
        ep, success = rollout_expert(env, seed, cfg.max_steps, cfg.steps_after_success)
        rollout_seconds += time.perf_counter() - start
        steps += ep.length
        if success:
            ep.sim_attrs["attempt"] = attempt
            with DatasetWriter(part_path, env_args={**env.env_args(), "part_of": task}) as writer:
                writer.add(ep, name="demo_0")
            return {
                "task": task,
                "episode": episode,
                "failed": attempt,
                "steps": steps,
                "rollout_seconds": rollout_seconds,
            }
    raise ExpertFailedError(
        f"{cfg.env_name} task {task!r}, episode {episode}: the scripted expert failed {cfg.max_attempts} "
        f"times in a row within {cfg.max_steps} steps (seeds episode_seed({cfg.seed}, {task!r}, {episode}, "
        f"0..{cfg.max_attempts - 1})). A longer horizon usually fixes it (collect --max-steps, benchmark "
        f"--set horizon=N): that is a new collection, so delete {Path(part_path).parent} first"
    )


# -- driver side --------------------------------------------------------------------------
def _parts_dir(out: Path) -> Path:
    return out.with_name(out.name + ".parts")


def _part_name(task: str, episode: int) -> str:
    return f"{task}__{episode:05d}.h5"


def _check_resume_config(parts: Path, cfg: CollectConfig) -> None:
    stamp = parts / "config.json"
    if stamp.exists():
        previous = json.loads(stamp.read_text())
        if previous != asdict(cfg):
            raise ValueError(
                f"{parts} holds an interrupted collection with another configuration "
                f"({previous}); delete that folder or collect with the same options"
            )
    else:
        write_json_atomic(stamp, asdict(cfg))


def _part_is_complete(path: Path) -> bool:
    try:
        with Dataset(path) as ds:
            return len(ds) == 1
    except Exception:
        return False


def collect(
    out: str | Path,
    cfg: CollectConfig,
    workers: int = 1,
    progress: bool = True,
    overwrite: bool = False,
    backend: str = "local",
    ray_address: str | None = None,
) -> CollectReport:
    """Collect `cfg.episodes_per_task` successful expert episodes per task into `out`, on `workers`
    local processes or Ray tasks (`backend`, see `anytraj.workers.map_unordered`): the same file either way.

    With `overwrite`, an existing `out` is replaced only once the new file is complete."""
    out = Path(out)
    if not isinstance(cfg, CollectConfig):
        raise TypeError(f"cfg must be a CollectConfig, got {type(cfg).__name__}")
    if not isinstance(workers, int) or isinstance(workers, bool) or workers < 1:
        raise ValueError(f"workers must be an integer >= 1, got {workers!r}")
    check_backend(backend, workers, ray_address)
    if out.is_dir():
        raise FileExistsError(f"--out {out} is a folder; give the dataset's file name, e.g. {out / 'data.h5'}")
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out} exists; remove it, pass --overwrite or choose another --out")
    out.parent.mkdir(parents=True, exist_ok=True)
    parts = _parts_dir(out).resolve()  # absolute: a Ray worker's working folder is not this one
    _check_resume_config(parts, cfg)

    units = [(task, ep) for task in cfg.tasks for ep in range(cfg.episodes_per_task)]
    todo = [u for u in units if not _part_is_complete(parts / _part_name(*u))]
    report = CollectReport(out=str(out), episodes=len(units), failed_attempts=0, resumed_units=len(units) - len(todo))
    report.failed_by_task = dict.fromkeys(cfg.tasks, 0)
    start = time.perf_counter()
    bar = tqdm(
        total=len(units),
        initial=len(units) - len(todo),
        desc="collect",
        unit="ep",
        disable=not progress,
    )
    cfg_dict = asdict(cfg)

    def record(result: dict) -> None:
        report.failed_attempts += result["failed"]
        report.failed_by_task[result["task"]] += result["failed"]
        report.env_steps += result["steps"]
        report.rollout_seconds += result["rollout_seconds"]
        bar.update(1)
        bar.set_postfix(
            retried=report.failed_attempts,
            steps_per_s=f"{report.env_steps / (time.perf_counter() - start):.0f}",
        )

    # In this process, on spawned workers (each opens its own EGL context) or as Ray tasks; none outlives this one.
    jobs = [(cfg_dict, t, e, str(parts / _part_name(t, e))) for t, e in todo]
    try:
        for result in map_unordered(_collect_unit, jobs, workers=workers, backend=backend, ray_address=ray_address):
            record(result)
    finally:
        _ENVS.clear()
    bar.close()
    report.seconds = time.perf_counter() - start
    _merge_parts(out, parts, units, cfg, progress)
    shutil.rmtree(parts)
    return report


def splits_for(cfg: CollectConfig) -> dict[str, list[tuple[str, int]]]:
    """Which (task, episode) units go in which split: per task the first `labeled_per_task`
    are action-labeled; of the action-free rest, the last `valid_fraction` are validation."""
    splits: dict[str, list[tuple[str, int]]] = {
        "labeled": [],
        "action_free": [],
        "train": [],
        "valid": [],
    }
    for task in cfg.tasks:
        free = list(range(cfg.labeled_per_task, cfg.episodes_per_task))
        n_valid = round(cfg.valid_fraction * len(free))
        if cfg.valid_fraction > 0 and n_valid == 0 and len(free) >= 2:
            n_valid = 1
        valid = set(free[len(free) - n_valid :])
        for ep in range(cfg.episodes_per_task):
            splits["labeled" if ep < cfg.labeled_per_task else "action_free"].append((task, ep))
            splits["valid" if ep in valid else "train"].append((task, ep))
    return splits


def _merge_parts(
    out: Path, parts: Path, units: list[tuple[str, int]], cfg: CollectConfig, progress: bool = True
) -> None:
    """Copy every part's episode into one file, in (task, episode) order, then validate it."""
    names = {unit: f"demo_{i}" for i, unit in enumerate(units)}
    labeled = {(t, e) for t, e in units if e < cfg.labeled_per_task}
    with atomic_file(out) as tmp:
        with h5py.File(tmp, "w") as dst:
            data = dst.create_group("data")
            total, env_args = 0, None
            for unit in tqdm(units, desc="merge", unit="ep", leave=False, disable=not progress):
                with h5py.File(parts / _part_name(*unit), "r") as src:
                    src.copy(src["data/demo_0"], data, name=names[unit])
                    part_args = json.loads(src["data"].attrs["env_args"])
                part_args.pop("part_of", None)
                if env_args is not None and part_args != env_args:
                    raise ValueError(f"{parts}: part {_part_name(*unit)} was made by env {part_args}, not {env_args}")
                env_args = part_args
                demo = data[names[unit]]
                demo.attrs["has_actions"] = unit in labeled
                demo.attrs["episode_index"] = unit[1]
                total += int(demo.attrs["num_samples"])
            data.attrs.update(_env_args_attrs(env_args or {}, cfg, total))
            for split, members in splits_for(cfg).items():
                dst.create_dataset(f"mask/{split}", data=np.array([names[u].encode() for u in members], dtype="S"))
        with Dataset(tmp):  # validates the merged file before it replaces anything
            pass


def _env_args_attrs(env_args: dict, cfg: CollectConfig, total: int) -> dict:
    """The merged file's data attrs: the env's own env_args ({"env_name", "type", "env_kwargs"}),
    plus the collected tasks and the whole collection config."""
    import anytraj
    from anytraj.data.format import FORMAT_VERSION

    env_args = {**env_args, "tasks": cfg.tasks, "collect": asdict(cfg)}
    return {
        "env_args": json.dumps(env_args),
        "total": total,
        "anytraj_format": FORMAT_VERSION,
        "anytraj_version": anytraj.__version__,
    }
