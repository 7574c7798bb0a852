"""Named splits of a dataset (its `mask/<split>` lists) as the pipeline uses them."""

from __future__ import annotations

from pathlib import Path

from anytraj.data.format import Dataset


def split_demos(ds: Dataset, split: str) -> list[str]:
    """Demo names of a split; `all` is every episode."""
    if split == "all":
        return list(ds.demo_names)
    if split not in ds.splits():
        raise ValueError(f"{ds.path}: no split {split!r}; it has {ds.splits()} (or use 'all')")
    return ds.mask(split)


def held_out_split(dataset: str | Path) -> str:
    """ "valid" when the dataset holds episodes out, else "all" (a dataset too small for it: tiny runs)."""
    with Dataset(dataset) as ds:
        return "valid" if "valid" in ds.splits() and ds.mask("valid") else "all"
