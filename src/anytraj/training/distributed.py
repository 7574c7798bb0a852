"""Process-group setup, the device, a deterministic sharded sampler and metric reduction.

The same script runs as one process or under `torchrun` / `accelerate launch`: both set
WORLD_SIZE, RANK and LOCAL_RANK (plus MASTER_ADDR/PORT), which is all this module reads.
"""

from __future__ import annotations

import atexit
import contextlib
import os
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import torch
import torch.distributed as dist
from torch.utils.data import Sampler


@dataclass(frozen=True)
class DistEnv:
    rank: int = 0
    local_rank: int = 0
    world_size: int = 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def is_distributed(self) -> bool:
        return self.world_size > 1


def detect() -> DistEnv:
    """Read the launcher's environment variables (a plain `python script.py` gives one process)."""
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", str(rank)))
    return DistEnv(rank=rank, local_rank=local_rank, world_size=world_size)


# Where training runs when the config names no device: "cpu" or "cuda" (set by `benchmark --device`, which keeps
# it out of the fingerprints: the device, like the CPU kind, is where a stage ran, not what it is).
DEVICE_ENV = "ANYTRAJ_TRAINING_DEVICE"


def pick_device(override: str | None, env: DistEnv) -> torch.device:
    """The config's device, else ANYTRAJ_TRAINING_DEVICE, else CUDA when available, else CPU. Each process uses
    its LOCAL_RANK GPU."""
    forced = os.environ.get(DEVICE_ENV) or None
    name = override or forced or ("cuda" if torch.cuda.is_available() else "cpu")
    source = "TrainConfig.device" if override else DEVICE_ENV
    try:
        device = torch.device(name)
    except RuntimeError as error:
        raise ValueError(f"{source}={name!r}: not a torch device ({error})") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"{source}={name!r}: torch sees no CUDA device on this machine")
    if device.type == "cuda":
        if device.index is None:
            device = torch.device("cuda", env.local_rank)
        torch.cuda.set_device(device)
    return device


TRAINING_DEVICES = ("cpu", "cuda")


@contextlib.contextmanager
def pinned_environ(name: str, value: str) -> Iterator[None]:
    """`os.environ[name] = value` inside the block (and in the workers it starts), the previous value after."""
    saved = os.environ.get(name)
    os.environ[name] = value
    try:
        yield
    finally:
        if saved is None:
            os.environ.pop(name, None)
        else:
            os.environ[name] = saved


@contextlib.contextmanager
def pinned_device(device: str | None) -> Iterator[None]:
    """Training on `device` ("cpu" or "cuda"; None: as the machine has it) inside the block, in this process and
    in the workers it starts (they inherit the environment, Ray tasks get it forwarded)."""
    if device is None:
        yield
        return
    if device not in TRAINING_DEVICES:
        raise ValueError(f"device must be one of {TRAINING_DEVICES}, got {device!r}")
    with pinned_environ(DEVICE_ENV, device):
        yield


def init_process_group(env: DistEnv, device: torch.device) -> None:
    """Join the launcher's process group once per process (nccl on CUDA, gloo on CPU)."""
    if not env.is_distributed or dist.is_initialized():
        return
    dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    # Kept for the life of the process (a script may call train() twice); torch warns if never destroyed.
    atexit.register(dist.destroy_process_group)


def per_rank_batch(global_batch: int, world_size: int) -> int:
    if global_batch % world_size:
        raise ValueError(f"batch_size {global_batch} (global) is not divisible by the {world_size} processes")
    return global_batch // world_size


class ShardedBatchSampler(Sampler[list[int]]):
    """Global batch b of epoch e is perm_e[b*B:(b+1)*B]; rank r takes its strided share [r::world].

    perm_e comes from `torch.Generator().manual_seed(seed + e)` (or is 0..n-1 without shuffle),
    so the sample order depends only on (seed, epoch, global batch), not on the number of
    processes or on torch internals. `start_batch` skips the batches a resumed run already did.
    Without drop_last the last, smaller batch is kept; ranks whose share of it is empty skip it
    (fine for evaluation, which has no collective inside its loop).
    """

    def __init__(
        self,
        num_samples: int,
        global_batch: int,
        *,
        seed: int = 0,
        rank: int = 0,
        world_size: int = 1,
        shuffle: bool = True,
        drop_last: bool = True,
    ) -> None:
        self.num_samples = num_samples
        self.global_batch = global_batch
        self.per_rank = per_rank_batch(global_batch, world_size)
        self.seed, self.rank, self.world_size = seed, rank, world_size
        self.shuffle, self.drop_last = shuffle, drop_last
        self.epoch = 0
        self.start_batch = 0

    def set_epoch(self, epoch: int, start_batch: int = 0) -> None:
        self.epoch, self.start_batch = epoch, start_batch

    @property
    def num_batches(self) -> int:
        """Global batches per epoch."""
        if self.drop_last:
            return self.num_samples // self.global_batch
        return -(-self.num_samples // self.global_batch)

    def _share(self, b: int) -> range:
        """Positions (in the permutation) of rank's part of global batch b."""
        end = min((b + 1) * self.global_batch, self.num_samples)
        return range(b * self.global_batch + self.rank, end, self.world_size)

    def __iter__(self) -> Iterator[list[int]]:
        if self.shuffle:
            order = torch.randperm(self.num_samples, generator=torch.Generator().manual_seed(self.seed + self.epoch))
        else:
            order = torch.arange(self.num_samples)
        order = order.tolist()
        for b in range(self.start_batch, self.num_batches):
            share = self._share(b)
            if len(share):
                yield [order[i] for i in share]

    def __len__(self) -> int:
        return sum(1 for b in range(self.start_batch, self.num_batches) if len(self._share(b)))


def weighted_means(sums: dict[str, float], count: float, env: DistEnv) -> dict[str, float]:
    """sum_ranks(sums[k]) / sum_ranks(count) for every key seen on any rank (collective when distributed)."""
    parts: list[Any] = [(sums, count)]
    if env.is_distributed:
        parts = [None] * env.world_size
        dist.all_gather_object(parts, (sums, count))
    total_count = sum(c for _, c in parts)
    total: dict[str, float] = {}
    for s, _ in parts:
        for k, v in s.items():
            total[k] = total.get(k, 0.0) + v
    return {k: v / total_count for k, v in sorted(total.items())} if total_count else {}


def gather_objects(obj: Any, env: DistEnv) -> list[Any]:
    """[obj of rank 0, obj of rank 1, ...] on every rank (collective when distributed)."""
    if not env.is_distributed:
        return [obj]
    out: list[Any] = [None] * env.world_size
    dist.all_gather_object(out, obj)
    return out


def barrier(env: DistEnv) -> None:
    if env.is_distributed:
        dist.barrier()
