"""Worker process pools whose workers end when their parent dies, however it dies (SIGKILL included).

    with worker_pool(2) as pool:
        futures = [pool.submit(fn, x) for x in xs]

A `ProcessPoolExecutor` only notices a dead parent when a worker next touches its queues, and a
worker busy with a long unit (an expert rollout, a tracked episode) finishes it first and writes
its result: after `kill -9` of the parent, workers lived on for minutes. Each worker started here
ends itself within about `POLL_SECONDS`:

- on Linux, `prctl(PR_SET_PDEATHSIG, SIGKILL)` has the kernel kill it the moment its parent goes;
- everywhere, a daemon thread polls `os.getppid()` and calls `os._exit` once the parent changed
  (the worker was re-parented: the parent is gone).

Both checks run before the caller's initializer, and the parent may already have died while the
worker was starting, so the parent pid is passed in and compared once right after the prctl.

`map_unordered(fn, jobs, workers=..., backend=...)` runs `fn(*job)` for every job and yields the
results as they finish, on one of two backends:

- "local": in this process (workers=1) or on a `worker_pool(workers)`;
- "ray": one Ray task per job (ray is imported only then), at most `workers` in flight, on a Ray
  instance started for the call (`workers` CPUs, shut down at the end, its processes killed by
  the kernel if this process dies) or on the cluster at `ray_address` / `RAY_ADDRESS` (outstanding
  tasks cancelled when the iteration ends early: Ctrl-C, an error, `close()`).

`map_graph(fn, jobs, after, ...)` runs jobs with dependencies as Ray tasks: job i starts once the jobs
`after[i]` have finished, each asking for its own resources (CPUs, GPUs).

`WorkerCache(size, close)` holds what a worker reuses between units (a loaded policy, a simulator): the
least recently used value is closed and dropped beyond `size`, and a caller that ran the units in its
own process clears it at the end, so that nothing outlives the call there (a notebook, a test session).

Layer 0: imports nothing from anytraj, so any layer may use it.
"""

from __future__ import annotations

import contextlib
import ctypes
import importlib.util
import itertools
import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from multiprocessing import get_context
from typing import Any

POLL_SECONDS = 0.5  # how often a worker checks that its parent is alive (the portable fallback)
PR_SET_PDEATHSIG = 1  # from <linux/prctl.h>
ORPHAN_EXIT_CODE = 70  # what a worker exits with when it finds its parent gone

BACKENDS = ("local", "ray")
RAY_VERSION = "2.60.0"  # the version pyproject.toml pins (named in the error when ray is missing)
# What Ray workers get in their environment (a cluster's workers do not inherit this process's):
# these defaults, then the driver's own value of every FORWARDED_ENV variable and ANYTRAJ_* one,
# then one OpenMP (torch) thread per task, as each task holds one CPU.
RAY_WORKER_ENV_DEFAULTS = {"MUJOCO_GL": "egl", "HF_HUB_OFFLINE": "1"}
FORWARDED_ENV = ("MUJOCO_GL", "PYOPENGL_PLATFORM", "HF_HUB_OFFLINE", "TRANSFORMERS_OFFLINE")
RAY_WAIT_SECONDS = 1.0  # ray.wait timeout: how soon Ctrl-C is noticed while every task runs

__all__ = ["BACKENDS", "POLL_SECONDS", "BackendUnavailableError", "WorkerCache", "check_backend", "init_worker", "map_graph",
           "map_unordered", "ray_worker_env", "worker_pool"]  # fmt: skip


class BackendUnavailableError(ImportError, ValueError):
    """The backend's package is not installed (a ValueError too, so the CLI prints it as one line)."""


def _set_parent_death_signal() -> bool:
    """Ask Linux to SIGKILL this process when its parent goes; False where that is not available."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0) == 0
    except (OSError, AttributeError):  # no libc / no prctl symbol
        return False


def _watch_parent(parent_pid: int, interval: float) -> None:
    while True:
        if os.getppid() != parent_pid:
            os._exit(ORPHAN_EXIT_CODE)
        time.sleep(interval)


def init_worker(
    parent_pid: int,
    parent_death_signal: bool,
    initializer: Callable[..., Any] | None = None,
    initargs: tuple[Any, ...] = (),
) -> None:
    """The pool initializer: tie this worker's life to `parent_pid`'s, then run the caller's initializer."""
    if parent_death_signal:
        _set_parent_death_signal()
    if os.getppid() != parent_pid:  # the parent died before (or while) the prctl took effect
        os._exit(ORPHAN_EXIT_CODE)
    threading.Thread(
        target=_watch_parent, args=(parent_pid, POLL_SECONDS), name="anytraj-parent-watch", daemon=True
    ).start()
    if initializer is not None:
        initializer(*initargs)


def worker_pool(
    workers: int,
    initializer: Callable[..., Any] | None = None,
    initargs: tuple[Any, ...] = (),
) -> ProcessPoolExecutor:
    """A `ProcessPoolExecutor` of `workers` spawned processes (spawn, not fork: each worker opens its
    own EGL context and torch state) that end when this process dies; `initializer(*initargs)` runs
    in each worker after the parent watch is set up. Submit to it from the thread that made it."""
    # PR_SET_PDEATHSIG fires when the *thread* that forked the worker exits, not only the process.
    # Python 3.11's ProcessPoolExecutor (spawn) starts workers inside submit(), in the submitting
    # thread, and replacements from its management thread, which lives as long as the pool. The main
    # thread lives as long as the process, so a pool made and fed on the main thread (every pool of
    # this package) can use it. A pool made on another thread could lose its workers when that thread
    # ends while the pool lives: there, only the getppid() poll (a dead parent noticed within
    # POLL_SECONDS) ties the workers to the parent.
    on_main_thread = threading.current_thread() is threading.main_thread()
    return ProcessPoolExecutor(
        max_workers=workers,
        mp_context=get_context("spawn"),
        initializer=init_worker,
        initargs=(os.getpid(), on_main_thread, initializer, tuple(initargs)),
    )


# -- backends ------------------------------------------------------------------------------


def check_backend(backend: str, workers: int = 1, ray_address: str | None = None) -> None:
    """Refuse an unknown backend, a worker count below 1, an address without Ray, or Ray when it is not
    installed; called before anything is written."""
    if backend not in BACKENDS:
        raise ValueError(f"--backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    if not isinstance(workers, int) or isinstance(workers, bool) or workers < 1:
        raise ValueError(f"--workers must be an integer >= 1, got {workers!r}")
    if ray_address is not None and backend != "ray":
        raise ValueError(f"--ray-address {ray_address!r} needs --backend ray")
    if backend == "ray" and importlib.util.find_spec("ray") is None:
        raise BackendUnavailableError(
            f"--backend ray needs Ray, which is not installed here: pip install 'ray=={RAY_VERSION}' "
            "(on this machine and on every node of the cluster)"
        )


class WorkerCache:
    """Values a worker process keeps between units, keyed by what they were made from; at most `size` of
    them. A Ray worker lives through many evaluations and collections, and a process that ran the units
    itself (workers=1) through many calls: unbounded, they kept every policy and simulator they ever made."""

    def __init__(self, size: int, close: Callable[[Any], None] | None = None) -> None:
        if size < 1:
            raise ValueError(f"WorkerCache size must be >= 1, got {size}")
        self.size, self._close = size, close
        self._values: dict[Any, Any] = {}  # insertion order = use order, the least recent first

    def get(self, key: Any, make: Callable[[], Any]) -> Any:
        """The value made for `key`, made now by `make()` if it is not held (the least recent dropped)."""
        if key in self._values:
            self._values[key] = self._values.pop(key)  # now the most recent
            return self._values[key]
        value = make()
        self._values[key] = value
        while len(self._values) > self.size:
            self._drop(next(iter(self._values)))
        return value

    def __contains__(self, key: Any) -> bool:
        return key in self._values

    def __len__(self) -> int:
        return len(self._values)

    def clear(self) -> None:
        """Close and drop every value (the end of a call that ran its units in this process)."""
        for key in list(self._values):
            self._drop(key)

    def _drop(self, key: Any) -> None:
        value = self._values.pop(key)
        if self._close is not None:
            self._close(value)


def map_unordered(
    fn: Callable[..., Any],
    jobs: Iterable[tuple[Any, ...]],
    *,
    workers: int = 1,
    backend: str = "local",
    initializer: Callable[..., Any] | None = None,
    initargs: tuple[Any, ...] = (),
    ray_address: str | None = None,
) -> Iterator[Any]:
    """`fn(*job)` for every job, yielded in the order they finish; the first error a job raises is
    raised here. `fn` and `initializer` must be module-level functions (pickled by name) and the jobs
    picklable. `initializer(*initargs)` runs once in each worker process before its first job (not in
    this process when backend="local" and workers=1: there the caller sets what it needs).

    The workers (processes, Ray tasks) end when the iteration does: exhausted, broken off (`close()`,
    or the generator collected) or interrupted. Results do not depend on the backend or the worker
    count as long as each job's result depends only on its arguments."""
    check_backend(backend, workers, ray_address)
    jobs = [tuple(job) for job in jobs]
    if backend == "ray":
        return _ray_map(fn, jobs, workers, initializer, tuple(initargs), ray_address)
    if workers <= 1:
        return (fn(*job) for job in jobs)
    return _pool_map(fn, jobs, workers, initializer, tuple(initargs))


def _pool_map(fn, jobs, workers, initializer, initargs) -> Iterator[Any]:
    pool = worker_pool(workers, initializer, initargs)  # made and fed on the consumer's thread
    try:
        futures = [pool.submit(fn, *job) for job in jobs]
        for future in as_completed(futures):
            yield future.result()
    finally:
        pool.shutdown(wait=True, cancel_futures=True)  # after an error: drop the jobs not started


def ray_worker_env() -> dict[str, str]:
    """The environment variables every Ray task of this package runs with (see RAY_WORKER_ENV_DEFAULTS)."""
    env = dict(RAY_WORKER_ENV_DEFAULTS)
    env.update({k: v for k, v in os.environ.items() if k in FORWARDED_ENV or k.startswith("ANYTRAJ_")})
    env["OMP_NUM_THREADS"] = "1"
    return env


_INITIALIZED: set = set()  # in a Ray worker process: the (initializer, initargs) already run there


def _ray_task(fn, job, initializer, initargs):
    """One job in a Ray worker process, which may run many: the initializer first, once per process."""
    if initializer is not None and (initializer, initargs) not in _INITIALIZED:
        initializer(*initargs)
        _INITIALIZED.add((initializer, initargs))
    return fn(*job)


def _ray_init(ray, address: str | None, workers: int) -> bool:
    """Connect to the cluster at `address` or RAY_ADDRESS; without either, start a local instance of
    `workers` CPUs (address "local": never a `ray start` instance found on this machine). True when
    it started a local instance."""
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")  # no usage reports (nor a network needed)
    options = {"include_dashboard": False, "log_to_driver": False, "logging_level": logging.WARNING}
    if address is None and not os.environ.get("RAY_ADDRESS"):
        # A new local instance turns on token auth (its token in ~/.ray) and says so on every start: not here.
        notice = logging.getLogger("ray._private.authentication.authentication_token_setup")
        level = notice.level
        notice.setLevel(logging.ERROR)
        try:
            ray.init(address="local", num_cpus=workers, **options)
        finally:
            notice.setLevel(level)
        return True
    try:
        ray.init(address=address, **options)
    except ConnectionError as error:
        where = f"--ray-address {address}" if address is not None else f"RAY_ADDRESS={os.environ['RAY_ADDRESS']}"
        raise ValueError(f"{where}: {error}") from error
    return False


def _ray_map(fn, jobs, workers, initializer, initargs, address) -> Iterator[Any]:
    if not jobs:  # nothing left to do (a resumed run): no cluster to start
        return
    with _ray_session(workers, address) as (ray, pending):
        task = ray.remote(_ray_task).options(num_cpus=1, runtime_env={"env_vars": ray_worker_env()})
        todo = iter(jobs)

        def submit(count: int) -> None:
            pending.extend(task.remote(fn, job, initializer, initargs) for job in itertools.islice(todo, count))

        submit(workers)
        while pending:
            _, result = _next_result(ray, pending)
            submit(1)
            yield result


def map_graph(
    fn: Callable[..., Any],
    jobs: list[tuple[Any, ...]],
    after: list[list[int]],
    workers: int = 1,
    ray_address: str | None = None,
    resources: list[dict[str, float]] | None = None,
    names: list[str] | None = None,
) -> Iterator[tuple[int, Any]]:
    """(i, fn(*jobs[i])) for every job, each a Ray task that starts once the jobs `after[i]` (indices) have
    finished, at most `workers` in flight, yielded in the order they finish; the first error a job raises is
    raised here. `resources[i]`: the Ray resources job i asks for (default {"num_cpus": 1}; e.g. "num_gpus");
    `names[i]`: what an error calls job i (default "job i").
    Where the cluster is started for the call (no `ray_address`), it has `workers` CPUs. As `map_unordered`'s
    Ray backend otherwise: the tasks end when the iteration does."""
    check_backend("ray", workers, ray_address)
    if len(after) != len(jobs) or any(not 0 <= d < len(jobs) or d == i for i, ds in enumerate(after) for d in ds):
        raise ValueError(f"after must list, for each of the {len(jobs)} jobs, indices of other jobs: {after}")
    _check_acyclic(after)  # before any cluster starts
    if not jobs:
        return
    resources = resources or [{} for _ in jobs]
    waiting, finished, running = set(range(len(jobs))), set(), {}
    with _ray_session(workers, ray_address) as (ray, pending):
        asked = [{"num_cpus": 1, **r} for r in resources]
        _check_feasible(ray.cluster_resources(), asked, names or [f"job {i}" for i in range(len(jobs))])
        task = ray.remote(_ray_task)

        def submit() -> None:
            for i in sorted(waiting):
                if len(pending) >= workers:
                    return
                if set(after[i]) <= finished:
                    options = {"num_cpus": 1, **resources[i]}
                    threads = str(max(1, int(options["num_cpus"])))  # a task computes with the CPUs it holds
                    env = {"env_vars": {**ray_worker_env(), "OMP_NUM_THREADS": threads}}
                    ref = task.options(runtime_env=env, **options).remote(fn, jobs[i], None, ())
                    waiting.discard(i)
                    running[ref] = i
                    pending.append(ref)

        submit()
        while pending:
            ref, result = _next_result(ray, pending)
            index = running.pop(ref)
            finished.add(index)
            submit()
            yield index, result


def _check_feasible(cluster: dict[str, float], asked: list[dict[str, float]], jobs: list[str]) -> None:
    """A job asking for more of a resource than the whole cluster has would wait forever: refuse it by name."""
    names = {"num_cpus": "CPU", "num_gpus": "GPU"}
    for job, resources in zip(jobs, asked, strict=True):
        for option, amount in resources.items():
            resource = names.get(option, option)
            have = cluster.get(resource, 0.0)
            if amount > have:
                raise ValueError(
                    f"{job} asks for {option}={amount}, and the Ray cluster has {resource} {have}: it would never start"
                )


def _check_acyclic(after: list[list[int]]) -> None:
    done: set[int] = set()
    while len(done) < len(after):
        ready = {i for i, deps in enumerate(after) if i not in done and set(deps) <= done}
        if not ready:
            stuck = sorted(set(range(len(after))) - done)
            raise ValueError(f"jobs {stuck} can never start: their dependencies form a cycle ({after})")
        done |= ready


def _next_result(ray, pending: list) -> tuple[Any, Any]:
    """(ref, result) of the next task of `pending` to finish (removed from it); its own exception re-raised."""
    while True:
        ready, _ = ray.wait(pending, num_returns=1, timeout=RAY_WAIT_SECONDS)
        if ready:
            break
    ref = ready[0]
    pending.remove(ref)
    try:
        return ref, ray.get(ref)
    except ray.exceptions.RayTaskError as error:  # the job's own exception, as a local run raises it
        if isinstance(error.cause, Exception):
            raise error.cause from error
        raise


@contextlib.contextmanager
def _ray_session(workers: int, address: str | None) -> Iterator[tuple[Any, list]]:
    """(ray, pending): Ray connected or started (a local instance of `workers` CPUs), and the list the caller
    keeps its outstanding task refs in, which are cancelled on the way out (Ctrl-C, an error, an early close)."""
    import ray

    started = not ray.is_initialized()  # else the caller's session: used, left running
    local, sigterm = False, None
    if started:
        if threading.current_thread() is threading.main_thread():
            sigterm = signal.getsignal(signal.SIGTERM)  # ray.init installs its own handler
        local = _ray_init(ray, address, workers)
    pending: list = []
    try:
        yield ray, pending
    finally:
        if not local:
            # On a cluster or in the caller's session: stop the tasks now, not when Ray notices the driver is
            # gone. Not force=True: it kills the worker, Ray retries the task as a system failure, and a retry
            # that completes meanwhile aborts the driver in Ray 2.60 ("Tried to complete task that was not
            # pending", seen once in a full test run: the process died with exit 1). A plain cancel interrupts
            # the task inside its worker and completes it once.
            for ref in pending:
                ray.cancel(ref, force=False)
        if started:
            # A local instance: every process of it ends (no cancel first: cancelling tasks that a Ctrl-C
            # already interrupted can abort the driver in Ray 2.60); a cluster: this driver disconnects.
            ray.shutdown()
            if sigterm is not None:
                signal.signal(signal.SIGTERM, sigterm)
