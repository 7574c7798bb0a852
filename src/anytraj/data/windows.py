"""The base of every HDF5-backed training set: the file opened lazily, the epoch, a sample's RNG.

    class MyWindows(H5WindowDataset):
        def __init__(self, dataset, ..., seed):
            super().__init__(dataset, seed)
            ...                                  # read what is small into memory
        def __getitem__(self, index):
            rng = self.sample_rng(index)         # the same draws for (seed, epoch, index) on any worker
            frames = self.file[f"data/{demo}/obs/{view}_rgb"][t]

The file handle is opened on first use in the process that reads (a DataLoader worker, the prefetch
thread's process) and never pickled: h5py handles do not cross process boundaries. The training loop
calls `set_epoch` before each epoch, so augmentation differs between epochs and is the same on every
machine and worker for one (seed, epoch, index).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import h5py
import numpy as np
import torch


class H5WindowDataset(torch.utils.data.Dataset):
    def __init__(self, dataset: str | Path, seed: int) -> None:
        self.path = Path(dataset)
        self.seed = seed
        self.epoch = 0
        self._file: h5py.File | None = None

    @property
    def file(self) -> h5py.File:
        """The dataset file, read-only, opened on first use in this process."""
        if self._file is None:
            self._file = h5py.File(self.path, "r")
        return self._file

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def sample_rng(self, index: int) -> np.random.Generator:
        """The augmentation randomness of sample `index` in this epoch: a function of (seed, epoch, index) only."""
        return np.random.default_rng([self.seed, self.epoch, index])

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "_file": None}
