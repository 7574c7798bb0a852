"""The training loop's prefetch thread: same batches in the same order, errors raised where they happen,
no thread left behind, and training bit-identical with and without it."""

from __future__ import annotations

import threading
import time

import pytest
import torch

from anytraj.training import train
from anytraj.training.prefetch import prefetch_depth, prefetched
from test_training import ToyDataset, base_config, fresh_model


def _prefetch_threads() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name == "anytraj-prefetch"]


@pytest.mark.parametrize("depth", [0, 1, 3])
def test_items_come_in_order(depth):
    assert list(prefetched(iter(range(50)), depth)) == list(range(50))
    assert not _prefetch_threads()


def test_the_thread_reads_ahead_while_the_consumer_works():
    read: list[int] = []

    def source():
        for i in range(10):
            read.append(i)
            yield i

    batches = prefetched(source(), depth=2)
    assert next(batches) == 0
    deadline = time.monotonic() + 5
    while len(read) < 3 and time.monotonic() < deadline:  # item 0 taken, 1 and 2 waiting in the queue
        time.sleep(0.01)
    assert read[:3] == [0, 1, 2]
    assert len(read) <= 4  # never more than depth ahead (+ the one being put)
    batches.close()


def test_an_error_in_the_source_is_raised_at_its_item():
    def source():
        yield 0
        yield 1
        raise OSError("bad.h5: truncated chunk")

    seen = []
    with pytest.raises(OSError, match=r"bad\.h5: truncated chunk"):
        for item in prefetched(source(), depth=2):
            seen.append(item)
    assert seen == [0, 1]
    assert not _prefetch_threads()


def test_closing_early_stops_the_thread():
    def endless():
        i = 0
        while True:
            yield i
            i += 1

    batches = prefetched(endless(), depth=2)
    assert [next(batches) for _ in range(3)] == [0, 1, 2]
    batches.close()
    assert not _prefetch_threads()


def test_prefetch_depth_comes_from_the_environment(monkeypatch):
    monkeypatch.delenv("ANYTRAJ_PREFETCH", raising=False)
    assert prefetch_depth() == 2
    monkeypatch.setenv("ANYTRAJ_PREFETCH", "0")
    assert prefetch_depth() == 0
    for bad in ("two", "-1"):
        monkeypatch.setenv("ANYTRAJ_PREFETCH", bad)
        with pytest.raises(ValueError, match="ANYTRAJ_PREFETCH"):
            prefetch_depth()


@pytest.mark.parametrize("num_workers", [0, 1])
def test_training_is_bit_identical_with_and_without_the_thread(num_workers, tmp_path, monkeypatch):
    weights = {}
    for depth in ("0", "2"):
        monkeypatch.setenv("ANYTRAJ_PREFETCH", depth)
        model = fresh_model()
        cfg = base_config(tmp_path / depth, epochs=2, num_workers=num_workers if depth == "2" else 0)
        result = train(model, ToyDataset(64), ToyDataset(24, seed=1), cfg)
        weights[depth] = (model.state_dict(), [h.get("train/loss") for h in result.history])
    (w0, h0), (w2, h2) = weights["0"], weights["2"]
    assert h0 == h2
    assert all(torch.equal(w0[k], w2[k]) for k in w0)
    assert not _prefetch_threads()


def test_an_interrupted_run_leaves_no_reading_thread(tmp_path):
    def interrupt(step: int, _values: dict) -> None:
        if step == 3:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train(fresh_model(), ToyDataset(64), None, base_config(tmp_path / "run"), on_step=interrupt)
    assert not _prefetch_threads()
