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

Layer 0: imports nothing from anytraj, so any layer may use it.
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from typing import Any

POLL_SECONDS = 0.5  # how often a worker checks that its parent is alive (the portable fallback)
PR_SET_PDEATHSIG = 1  # from <linux/prctl.h>
ORPHAN_EXIT_CODE = 70  # what a worker exits with when it finds its parent gone

__all__ = ["POLL_SECONDS", "init_worker", "worker_pool"]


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
