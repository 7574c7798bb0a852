"""Ctrl-C at a step boundary: an interrupt that lands inside a training step's update waits for its end.

A KeyboardInterrupt raised between `optimizer.step()` and the step's bookkeeping leaves the optimizer half
updated, so the loop could only keep the previous resume point (seen: a `kill` of a tiny run lost every step it
had made). While `held`, SIGINT and SIGTERM are recorded instead of handled, and handled on leaving the block,
where the step is complete and the loop saves it. Only the Python-level handlers are wrapped (Ctrl-C's
`default_int_handler`, the CLI's SIGTERM-as-Ctrl-C); a signal at its default or ignored is left alone. Main
thread only: Python runs signal handlers there.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Callable, Iterator
from types import FrameType
from typing import Any

SIGNALS = (signal.SIGINT, signal.SIGTERM)


class StepBoundaryInterrupts:
    """Context manager for a training run; `held()` around each step's update (see the module docstring)."""

    def __init__(self) -> None:
        self.holding = False
        self.pending: tuple[Callable[..., Any], int, FrameType | None] | None = None
        self.saved: dict[int, Callable[..., Any]] = {}

    def __enter__(self) -> StepBoundaryInterrupts:
        if threading.current_thread() is threading.main_thread():
            for sig in SIGNALS:
                handler = signal.getsignal(sig)
                if callable(handler):
                    self.saved[sig] = handler
                    signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc: object) -> None:
        for sig, handler in self.saved.items():
            signal.signal(sig, handler)
        self.saved.clear()

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        handler = self.saved[signum]
        if self.holding:
            self.pending = (handler, signum, frame)
        else:
            handler(signum, frame)

    @contextlib.contextmanager
    def held(self) -> Iterator[None]:
        """Signals arriving inside the block are handled when it completes (not when it raises: its own error wins)."""
        self.holding = True
        try:
            yield
        finally:
            self.holding = False
        if self.pending is not None:
            handler, signum, frame = self.pending
            self.pending = None
            handler(signum, frame)  # e.g. raises KeyboardInterrupt, now at the step boundary
