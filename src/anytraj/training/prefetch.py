"""Batches loaded on a background thread while the model computes on the previous one.

    for batch in prefetched(islice(loader, n), depth=2):
        ...

Loading (HDF5 reads, numpy augmentation, collation) mostly releases the GIL, so a thread overlaps
it with the step's torch kernels without a worker process (no copy of the dataset, no start-up per
epoch, nothing to outlive the parent). The batches are the same objects in the same order as the
plain iterator gives: datasets draw their randomness from (seed, epoch, index), never from a global
RNG, so training is bit-identical with and without the thread.
"""

from __future__ import annotations

import os
import queue
import threading
from collections.abc import Iterable, Iterator
from typing import TypeVar

T = TypeVar("T")

_DONE = object()  # the end of the source


class _Failure:
    """An exception raised by the source, carried to the consumer's thread."""

    def __init__(self, error: BaseException) -> None:
        self.error = error


def prefetched(source: Iterable[T], depth: int = 2) -> Iterator[T]:
    """Yield `source`'s items in order, reading up to `depth` ahead on a daemon thread (depth 0: inline).

    An exception in the source is raised here, at the item where it happened. Closing the generator
    (a break, an exception in the consumer, Ctrl-C) stops the thread after the item it is reading."""
    if depth <= 0:
        yield from source
        return
    items: queue.Queue = queue.Queue(maxsize=depth)
    stop = threading.Event()

    def put(item: object) -> bool:
        """Wait for room unless told to stop; False once stopped."""
        while not stop.is_set():
            try:
                items.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def produce() -> None:
        try:
            for item in source:
                if not put(item):
                    return
        except BaseException as error:
            put(_Failure(error))
            return
        put(_DONE)

    thread = threading.Thread(target=produce, name="anytraj-prefetch", daemon=True)
    thread.start()
    try:
        while True:
            item = items.get()
            if item is _DONE:
                return
            if isinstance(item, _Failure):
                raise item.error
            yield item
    finally:
        stop.set()
        thread.join()


def prefetch_depth() -> int:
    """Batches read ahead in training: 2, or ANYTRAJ_PREFETCH (0 loads inline, as before the thread)."""
    value = os.environ.get("ANYTRAJ_PREFETCH", "2")
    try:
        depth = int(value)
    except ValueError:
        raise ValueError(
            f"ANYTRAJ_PREFETCH must be a whole number of batches (0 turns it off), got {value!r}"
        ) from None
    if depth < 0:
        raise ValueError(f"ANYTRAJ_PREFETCH must be >= 0, got {depth}")
    return depth
