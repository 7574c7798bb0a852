"""One dataset from several: every episode of each, with its splits (e.g. another arm's action-free
videos beside this arm's labeled demonstrations, for the cross-embodiment experiment).

Episodes keep everything they hold (frames, proprio, actions, states, sim/ scene, seeds) and are
renamed demo_0.. in source order; each split of the result is the union of the sources' splits.
The sources must agree on the simulator, the views and the image size. Written to a temporary file,
then renamed; every source is checked before anything is written.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from tqdm.auto import tqdm

from anytraj.data.format import Dataset, DatasetWriter


def _signature(ds: Dataset) -> tuple[Any, ...]:
    first = ds.demo_names[0]
    sizes = tuple(ds.episode(first, keys=[f"{v}_rgb"]).obs[f"{v}_rgb"].shape[1:] for v in ds.views())
    return ds.env_args.get("env_name"), tuple(ds.views()), sizes


def merge_datasets(sources: list[str | Path], out: str | Path, progress: bool = True) -> dict[str, Any]:
    """Write the episodes of `sources` (in order) into one dataset at `out`. Returns a summary."""
    if len(sources) < 2:
        raise ValueError(f"merge_datasets needs at least two source datasets, got {len(sources)}")
    signatures, env_args, total = [], [], 0
    for path in sources:
        with Dataset(path) as ds:
            if not ds.demo_names:
                raise ValueError(f"{path}: holds no episodes")
            signatures.append(_signature(ds))
            env_args.append(ds.env_args)
            total += len(ds)
    for path, signature in zip(sources[1:], signatures[1:], strict=True):
        if signature != signatures[0]:
            raise ValueError(
                f"{path}: (simulator, views, frame sizes) {signature} differ from {sources[0]}'s "
                f"{signatures[0]}: datasets of one experiment share them"
            )
    merged_args = {
        **env_args[0],
        "composed_from": [{"path": str(p), "env_args": a} for p, a in zip(sources, env_args, strict=True)],
    }
    merged_args.pop("collect", None)  # no single collection made this dataset
    splits: dict[str, list[str]] = {}
    with (
        DatasetWriter(out, env_args=merged_args) as writer,
        tqdm(total=total, desc="merge", unit="ep", disable=not progress) as bar,
    ):
        for path in sources:
            with Dataset(path) as ds:
                for demo in ds.demo_names:
                    name = writer.add(ds.episode(demo))
                    for split in ds.splits():
                        if demo in set(ds.mask(split)):
                            splits.setdefault(split, []).append(name)
                    bar.update(1)
        for split, names in splits.items():
            writer.set_mask(split, names)
    with Dataset(out):  # the result opens and validates
        pass
    return {"dataset": str(out), "episodes": total, "splits": {k: len(v) for k, v in splits.items()}}
