"""Named splits of a dataset (its `mask/<split>` lists) as the pipeline uses them."""

from __future__ import annotations

from pathlib import Path

from anytraj.data.format import Dataset, DatasetFormatError, libero_import_hint


def split_demos(ds: Dataset, split: str) -> list[str]:
    """Demo names of a split; `all` is every episode."""
    if split == "all":
        return list(ds.demo_names)
    if split not in ds.splits():
        if ds.libero_as_published:
            raise ValueError(libero_import_hint(ds.path))
        raise ValueError(f"{ds.path}: no split {split!r}; it has {ds.splits()} (or use 'all')")
    names = ds.mask(split)
    if not names:  # every reader of a named split needs an episode of it
        raise DatasetFormatError(f"{ds.path} mask/{split}: the split is empty, expected at least one episode")
    return names


def held_out_split(dataset: str | Path) -> str:
    """ "valid" when the dataset holds episodes out, else "all" (a dataset too small for it: tiny runs)."""
    with Dataset(dataset) as ds:
        return "valid" if "valid" in ds.splits() and ds.mask("valid") else "all"


def training_videos(ds: Dataset) -> list[str]:
    """Every episode a model may learn from: the `train` split, or (a dataset without one) every episode
    outside `valid`."""
    if "train" in ds.splits():
        return ds.mask("train")
    held_out = set(ds.mask("valid")) if "valid" in ds.splits() else set()
    return [d for d in ds.demo_names if d not in held_out]


def action_free_training_demos(ds: Dataset) -> list[str]:
    """The training episodes whose actions are not for training (action-free videos), in dataset order."""
    return [d for d in training_videos(ds) if not ds.attrs(d)["has_actions"]]


def held_out_videos(ds: Dataset) -> list[str]:
    """The held-out episodes (`valid`), empty when the dataset has none (tiny runs)."""
    return ds.mask("valid") if "valid" in ds.splits() else []
