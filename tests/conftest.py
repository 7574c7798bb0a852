"""Shared fixtures: one small real Meta-World dataset, collected once per test session."""

from __future__ import annotations

import atexit
import os
import shutil
import tempfile
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")
# The measured inference precisions go to a cache of this session (and its subprocesses), not the user's.
if not os.environ.get("ANYTRAJ_CACHE_DIR"):
    os.environ["ANYTRAJ_CACHE_DIR"] = tempfile.mkdtemp(prefix="anytraj-test-cache-")
    atexit.register(shutil.rmtree, os.environ["ANYTRAJ_CACHE_DIR"], True)

# anytraj before torch, as the CLI imports them: MKL's kernels are chosen when torch loads (anytraj/mkl_vendor.py)
import anytraj  # noqa: F401

# isort: split
import pytest
import torch

from anytraj.envs.collect import CollectConfig, collect

# The suite must pass with any torch thread count: `ANYTRAJ_TEST_TORCH_THREADS=1 make test` runs it on one.
if os.environ.get("ANYTRAJ_TEST_TORCH_THREADS"):
    torch.set_num_threads(int(os.environ["ANYTRAJ_TEST_TORCH_THREADS"]))

TINY_TASKS = ["reach", "button-press-topdown"]


@pytest.fixture(scope="session")
def tiny_config() -> CollectConfig:
    return CollectConfig(tasks=TINY_TASKS, episodes_per_task=2, labeled_per_task=1, image_size=64, seed=0)


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory, tiny_config) -> str:
    """2 tasks x 2 expert episodes at 64 px, collected with the real simulator."""
    out = tmp_path_factory.mktemp("data") / "tiny.h5"
    collect(out, tiny_config, workers=1, progress=False)
    return str(out)


@pytest.fixture(scope="session")
def tiny_tracks(tiny_dataset) -> str:
    """Exact sim tracks of the tiny dataset, in its default sidecar (`tiny.tracks.h5`)."""
    from anytraj.tracking.annotate import AnnotateConfig, annotate
    from anytraj.tracking.sampling import SamplingConfig

    return str(
        annotate(tiny_dataset, AnnotateConfig(sampling=SamplingConfig(grid_size=8, num_points=48)), progress=False)
    )


@pytest.fixture(autouse=True, scope="module")
def memory_given_back_after_each_module(request):
    """A suite process runs for many minutes: after each module, collect its cycles and hand freed heap back to
    the system (glibc keeps it otherwise), so that the process does not grow past the machine. With
    ANYTRAJ_TEST_RSS_LOG set (`make test` sets it), each module's resident memory after it is appended there."""
    yield
    import contextlib
    import ctypes
    import gc

    gc.collect()
    with contextlib.suppress(OSError, AttributeError):  # not glibc: nothing to trim
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    log = os.environ.get("ANYTRAJ_TEST_RSS_LOG")
    if log:
        status = Path("/proc/self/status").read_text()
        rss_kb = next((int(line.split()[1]) for line in status.splitlines() if line.startswith("VmRSS:")), -1)
        with open(log, "a") as f:
            f.write(f"{request.module.__name__} {rss_kb // 1024} MB\n")


@pytest.fixture(autouse=True)
def torch_threads_are_left_alone():
    """No library call may change torch's process-wide thread count without restoring it (a test that
    ran after one that did would run on another thread count than it was written for)."""
    before = torch.get_num_threads()
    yield
    assert torch.get_num_threads() == before, "the test left torch on another thread count"


@pytest.fixture
def native_bf16(monkeypatch, tmp_path):
    """A CPU with native bf16 (the CPU's flag is the boundary replaced: on a CPU without it bf16 is emulated,
    slow but exact), an empty cache folder, nothing forced, nothing chosen yet in this process."""
    from anytraj.training import precision

    monkeypatch.setattr(precision, "cpu_has_native_bf16", lambda: True)
    monkeypatch.setenv(precision.CACHE_ENV, str(tmp_path))
    monkeypatch.delenv(precision.INFERENCE_ENV, raising=False)
    monkeypatch.setattr(precision, "_CHOSEN", {})
    return tmp_path / precision.INFERENCE_CACHE_FILE


# Tiny model sizes for tests that need a trained track transformer and policies (seconds to train).
TINY_TT = {"dim": 32, "depth": 1, "heads": 2}
TINY_POLICY = {"spatial_dim": 32, "spatial_depth": 1, "spatial_heads": 2, "temporal_dim": 32, "temporal_depth": 1,
               "temporal_heads": 2, "head_hidden": 64, "frame_history": 3}  # fmt: skip


@pytest.fixture(scope="session")
def tiny_train_config():
    """out, steps -> a fast fp32 TrainConfig without progress bars or TensorBoard."""
    from anytraj.training.config import TrainConfig

    def make(out, steps: int) -> TrainConfig:
        return TrainConfig(out_dir=str(out), max_steps=steps, batch_size=8, lr=1e-3, warmup_steps=1,
                           precision="fp32", progress=False, tensorboard=False, log_every=2)  # fmt: skip

    return make


@pytest.fixture(scope="session")
def tiny_policies(tiny_dataset, tiny_tracks, tiny_train_config, tmp_path_factory) -> dict:
    """A tiny track transformer and the ATM and BC policies trained on it for 4 steps: their run folders."""
    from anytraj.models.training_track_transformer import train_track_transformer
    from anytraj.policies import train_policy

    root = tmp_path_factory.mktemp("policy")
    tt = train_track_transformer(tiny_dataset, tiny_train_config(root / "tt", 4), model_overrides=TINY_TT)
    atm = train_policy("atm", tiny_dataset, tiny_train_config(root / "atm", 4),
                       upstream={"track_transformer": tt.last_path}, labeled_per_task=1, overrides=TINY_POLICY)  # fmt: skip
    bc = train_policy("bc", tiny_dataset, tiny_train_config(root / "bc", 4), labeled_per_task=1, overrides=TINY_POLICY)
    return {"atm": atm.last_path, "bc": bc.last_path, "tt": tt.last_path}
