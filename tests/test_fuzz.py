"""Fuzz: malformed datasets, sidecars, checkpoints and command lines, through the CLI in-process.

Every case copies the session fixtures (`tiny_dataset`, `tiny_tracks`, and two checkpoints trained
for one step here) into its own folder, breaks one thing, runs `anytraj.cli.main([...])` and
asserts: exit code 2, one line on stderr that names the file and the key or flag, no traceback,
nothing new left in the folder, and every file that was there byte-identical afterwards.

`ANYTRAJ_FUZZ_TALLY=PATH` appends one JSON line per case (traceback / accepted / left output / unclear
message / source changed) for the issue's before-and-after counts; `ANYTRAJ_FUZZ_TIMEOUT=S` stops a
case that still runs after S seconds (counted as accepted: a bad input that was not refused).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import h5py
import numpy as np
import pytest

from anytraj.cli import main

D0, D1, D2 = "data/demo_0", "data/demo_1", "data/demo_2"  # demo_0 is labeled, demo_1 action-free
TINY_TT = ["--set", "dim=32", "--set", "depth=1", "--set", "heads=2"]


# ----------------------------------------------------------------------------- the workspace


@dataclass
class Sources:
    dataset: Path
    tracks: Path
    track_ckpt: Path
    policy_ckpt: Path


class Workspace:
    """A case's folder; the fixtures are copied in on first use (then broken by the case)."""

    def __init__(self, root: Path, sources: Sources) -> None:
        self.root, self.sources = root, sources

    @cached_property
    def dataset(self) -> Path:
        return Path(shutil.copy(self.sources.dataset, self.root / "tiny.h5"))

    @cached_property
    def tracks(self) -> Path:
        self.dataset  # noqa: B018 - the sidecar lives next to its dataset
        return Path(shutil.copy(self.sources.tracks, self.root / "tiny.tracks.h5"))

    @cached_property
    def tt(self) -> Path:
        return Path(shutil.copytree(self.sources.track_ckpt, self.root / "tt"))

    @cached_property
    def policy(self) -> Path:
        return Path(shutil.copytree(self.sources.policy_ckpt, self.root / "bc"))

    def out(self, name: str) -> str:
        return str(self.root / name)


@pytest.fixture(scope="module")
def sources(tiny_dataset, tiny_tracks, tmp_path_factory) -> Sources:
    from anytraj.models.training_track_transformer import train_track_transformer
    from anytraj.policies import train_policy
    from anytraj.training.config import TrainConfig

    root = tmp_path_factory.mktemp("fuzz_ckpts")

    def cfg(name: str) -> TrainConfig:
        return TrainConfig(out_dir=str(root / name), max_steps=1, batch_size=4, lr=1e-3, warmup_steps=0,
                           precision="fp32", progress=False, tensorboard=False)  # fmt: skip

    tt = train_track_transformer(tiny_dataset, cfg("tt"), model_overrides={"dim": 32, "depth": 1, "heads": 2})
    policy = {"spatial_dim": 32, "spatial_depth": 1, "spatial_heads": 2, "temporal_dim": 32, "temporal_depth": 1,
              "temporal_heads": 2, "head_hidden": 64, "frame_history": 3}  # fmt: skip
    bc = train_policy("bc", tiny_dataset, cfg("bc"), labeled_per_task=1, overrides=policy)
    return Sources(Path(tiny_dataset), Path(tiny_tracks), tt.last_path, bc.last_path)


# ----------------------------------------------------------------------------- the cases


@dataclass
class Case:
    id: str
    build: Callable[[Workspace], list[str]]  # breaks what it needs, returns the command line
    expect: tuple[str, ...]  # substrings of the error line (file name, key, flag)
    xfail: str | None = None


CASES: list[Case] = []


def case(id: str, build: Callable[[Workspace], list[str]], *expect: str, xfail: str | None = None) -> None:
    assert id not in {c.id for c in CASES}, id
    CASES.append(Case(id, build, expect, xfail))


def edit(path: Path, fn: Callable[[h5py.File], object]) -> Path:
    with h5py.File(path, "a") as f:
        fn(f)
    return path


def rewrite(f: h5py.File, key: str, data: np.ndarray) -> None:
    """Replace a dataset, keeping its attrs."""
    attrs = dict(f[key].attrs)
    del f[key]
    f[key] = data
    f[key].attrs.update(attrs)


def truncate(path: Path, keep: float | int) -> Path:
    data = path.read_bytes()
    n = int(len(data) * keep) if isinstance(keep, float) else keep
    path.write_bytes(data[:n])
    return path


def garbage(path: Path, n: int = 4096) -> Path:
    path.write_bytes(np.random.default_rng(0).integers(0, 256, n, dtype=np.uint8).tobytes())
    return path


def sparse_huge(f: h5py.File, demo: str = D1, T: int = 20_000, contiguous: bool = False) -> None:
    """Declare `demo` T frames long while storing only frame 0 (a small file claiming a huge episode)."""
    grp = f[demo]
    old = int(grp.attrs["num_samples"])
    found: list[str] = []
    grp.visititems(lambda n, o: found.append(o.name) if isinstance(o, h5py.Dataset) and o.shape[:1] == (old,) else None)
    for name in found:
        first, shape, dtype, attrs = f[name][:1], f[name].shape, f[name].dtype, dict(f[name].attrs)
        del f[name]
        chunks = None if contiguous else (1, *shape[1:])
        ds = f.create_dataset(name, shape=(T, *shape[1:]), dtype=dtype, chunks=chunks)
        if not contiguous:
            ds[0] = first[0]
        ds.attrs.update(attrs)
    grp.attrs["num_samples"] = T
    f["data"].attrs["total"] = int(f["data"].attrs["total"]) - old + T


def info(mutate: Callable[[h5py.File], object]) -> Callable[[Workspace], list[str]]:
    return lambda ws: ["info", str(edit(ws.dataset, mutate))]


# --- malformed datasets (read by `info`; a few through the commands that read more) --------------

for frac in (0.5, 0.9, 0.999):
    case(f"dataset-truncated-{frac}", lambda ws, frac=frac: ["info", str(truncate(ws.dataset, frac))], "tiny.h5")
case("dataset-truncated-to-1k", lambda ws: ["info", str(truncate(ws.dataset, 1024))], "tiny.h5")
case("dataset-empty-file", lambda ws: ["info", str(truncate(ws.dataset, 0))], "tiny.h5")
case("dataset-garbage", lambda ws: ["info", str(garbage(ws.dataset))], "tiny.h5")
case("dataset-is-a-folder", lambda ws: ["info", str(Path(ws.out("folder.h5")).mkdir() or ws.out("folder.h5"))],
     "folder.h5")  # fmt: skip

DATASET_BREAKS: dict[str, tuple[Callable[[h5py.File], object], tuple[str, ...]]] = {
    "rgb-float": (lambda f: rewrite(f, f"{D1}/obs/agentview_rgb", f[f"{D1}/obs/agentview_rgb"][()] / 255), ("demo_1", "obs/agentview_rgb")),
    "rgb-3d": (lambda f: rewrite(f, f"{D1}/obs/agentview_rgb", f[f"{D1}/obs/agentview_rgb"][..., 0]), ("demo_1", "obs/agentview_rgb")),
    "rgba": (lambda f: rewrite(f, f"{D1}/obs/eye_in_hand_rgb", np.zeros((66, 64, 64, 4), np.uint8)), ("demo_1", "obs/eye_in_hand_rgb")),
    "rgb-int16": (lambda f: rewrite(f, f"{D1}/obs/agentview_rgb", f[f"{D1}/obs/agentview_rgb"][()].astype(np.int16)), ("demo_1", "obs/agentview_rgb")),
    "proprio-float64": (lambda f: rewrite(f, f"{D1}/obs/ee_pos", f[f"{D1}/obs/ee_pos"][()].astype(np.float64)), ("demo_1", "obs/ee_pos")),
    "proprio-int": (lambda f: rewrite(f, f"{D1}/obs/ee_pos", f[f"{D1}/obs/ee_pos"][()].astype(np.int32)), ("demo_1", "obs/ee_pos")),
    "proprio-3d": (lambda f: rewrite(f, f"{D1}/obs/ee_pos", f[f"{D1}/obs/ee_pos"][()][..., None]), ("demo_1", "obs/ee_pos")),
    "actions-float64": (lambda f: rewrite(f, f"{D0}/actions", f[f"{D0}/actions"][()].astype(np.float64)), ("demo_0", "actions")),
    "actions-int": (lambda f: rewrite(f, f"{D0}/actions", f[f"{D0}/actions"][()].astype(np.int64)), ("demo_0", "actions")),
    "actions-1d": (lambda f: rewrite(f, f"{D0}/actions", f[f"{D0}/actions"][:, 0]), ("demo_0", "actions")),
    "states-float32": (lambda f: rewrite(f, f"{D1}/states", f[f"{D1}/states"][()].astype(np.float32)), ("demo_1", "states")),
    "proprio-short": (lambda f: rewrite(f, f"{D1}/obs/ee_pos", f[f"{D1}/obs/ee_pos"][:-1]), ("demo_1", "obs/ee_pos")),
    "rgb-short": (lambda f: rewrite(f, f"{D1}/obs/eye_in_hand_rgb", f[f"{D1}/obs/eye_in_hand_rgb"][:-3]), ("demo_1", "obs/eye_in_hand_rgb")),
    "actions-short": (lambda f: rewrite(f, f"{D0}/actions", f[f"{D0}/actions"][:-2]), ("demo_0", "actions")),
    "states-short": (lambda f: rewrite(f, f"{D1}/states", f[f"{D1}/states"][1:]), ("demo_1", "states")),
    "extrinsics-short": (lambda f: rewrite(f, f"{D1}/sim/agentview/extrinsics", np.zeros((3, 4, 4))), ("demo_1", "sim/agentview/extrinsics")),
    "num-samples-wrong": (lambda f: f[D1].attrs.__setitem__("num_samples", 67), ("demo_1", "num_samples")),
    "num-samples-string": (lambda f: f[D1].attrs.__setitem__("num_samples", "66"), ("demo_1", "num_samples")),
    "num-samples-float": (lambda f: f[D1].attrs.__setitem__("num_samples", 66.5), ("demo_1", "num_samples")),
    "num-samples-negative": (lambda f: f[D1].attrs.__setitem__("num_samples", -1), ("demo_1", "num_samples")),
    "num-samples-bool": (lambda f: f[D1].attrs.__setitem__("num_samples", True), ("demo_1", "num_samples")),
    "has-actions-string": (lambda f: f[D1].attrs.__setitem__("has_actions", "False"), ("demo_1", "has_actions")),
    "has-actions-int": (lambda f: f[D1].attrs.__setitem__("has_actions", 0), ("demo_1", "has_actions")),
    "success-string": (lambda f: f[D1].attrs.__setitem__("success", "yes"), ("demo_1", "success")),
    "seed-string": (lambda f: f[D1].attrs.__setitem__("seed", "3"), ("demo_1", "seed")),
    "seed-float": (lambda f: f[D1].attrs.__setitem__("seed", 3.5), ("demo_1", "seed")),
    "instruction-int": (lambda f: f[D1].attrs.__setitem__("instruction", 5), ("demo_1", "instruction")),
    "task-array": (lambda f: f[D1].attrs.__setitem__("task", np.arange(3)), ("demo_1", "task")),
    "nan-actions": (lambda f: f[f"{D0}/actions"].__setitem__((3, 1), np.nan), ("demo_0", "actions")),
    "inf-actions": (lambda f: f[f"{D0}/actions"].__setitem__((0, 0), -np.inf), ("demo_0", "actions")),
    "nan-proprio": (lambda f: f[f"{D1}/obs/gripper_states"].__setitem__((5, 0), np.nan), ("demo_1", "obs/gripper_states")),
    "inf-states": (lambda f: f[f"{D1}/states"].__setitem__((2, 4), np.inf), ("demo_1", "states")),
    "no-obs-group": (lambda f: f.__delitem__(f"{D1}/obs"), ("demo_1", "obs")),
    "one-episode-lacks-a-view": (lambda f: f.__delitem__(f"{D1}/obs/agentview_rgb"), ("demo_1", "agentview_rgb")),
    "one-episode-lacks-proprio": (lambda f: f.__delitem__(f"{D2}/obs/joint_states"), ("demo_2", "joint_states")),
    "one-episode-extra-view": (lambda f: f.create_dataset(f"{D1}/obs/extra_rgb", data=f[f"{D1}/obs/agentview_rgb"][()]), ("demo_1", "extra_rgb")),
    "one-episode-extra-proprio": (lambda f: f.create_dataset(f"{D1}/obs/extra", data=np.zeros((66, 2), np.float32)), ("demo_1", "obs/extra")),
    "labeled-without-actions": (lambda f: f.__delitem__(f"{D0}/actions"), ("demo_0", "actions")),
    "actions-dims-differ": (lambda f: rewrite(f, f"{D2}/actions", np.zeros((69, 7), np.float32)), ("demo_2", "actions")),
    "no-attr-instruction": (lambda f: f[D1].attrs.__delitem__("instruction"), ("demo_1", "instruction")),
    "no-attr-num-samples": (lambda f: f[D1].attrs.__delitem__("num_samples"), ("demo_1", "num_samples")),
    "no-attr-has-actions": (lambda f: f[D1].attrs.__delitem__("has_actions"), ("demo_1", "has_actions")),
    "no-data-group": (lambda f: f.__delitem__("data"), ("data",)),
    "no-env-args": (lambda f: f["data"].attrs.__delitem__("env_args"), ("env_args",)),
    "env-args-not-json": (lambda f: f["data"].attrs.__setitem__("env_args", "{env: 1"), ("env_args",)),
    "env-args-a-list": (lambda f: f["data"].attrs.__setitem__("env_args", "[1, 2]"), ("env_args",)),
    "format-unknown": (lambda f: f["data"].attrs.__setitem__("anytraj_format", 99), ("anytraj_format",)),
    "format-string": (lambda f: f["data"].attrs.__setitem__("anytraj_format", "one"), ("anytraj_format",)),
    "total-wrong": (lambda f: f["data"].attrs.__setitem__("total", 1), ("total",)),
    "total-string": (lambda f: f["data"].attrs.__setitem__("total", "248"), ("total",)),
    "train-valid-overlap": (lambda f: rewrite(f, "mask/valid", np.array([b"demo_3"])), ("mask/valid", "demo_3")),
    "labeled-action-free-overlap": (lambda f: rewrite(f, "mask/action_free", np.array([b"demo_0", b"demo_1", b"demo_3"])), ("mask/action_free", "demo_0")),
    "split-duplicates": (lambda f: rewrite(f, "mask/train", np.array([b"demo_0", b"demo_1", b"demo_1"])), ("mask/train", "demo_1")),
    "split-unknown-demo": (lambda f: rewrite(f, "mask/labeled", np.array([b"demo_0", b"demo_9"])), ("mask/labeled", "demo_9")),
    "split-2d": (lambda f: rewrite(f, "mask/train", np.array([[b"demo_0"], [b"demo_1"]])), ("mask/train",)),
    "split-ints": (lambda f: rewrite(f, "mask/train", np.array([0, 1])), ("mask/train",)),
    "mask-a-dataset": (lambda f: (f.__delitem__("mask"), f.create_dataset("mask", data=np.zeros(3))), ("mask",)),
    "demo-a-dataset": (lambda f: (f.__delitem__(D1), f.create_dataset(D1, data=np.zeros(3))), ("demo_1",)),
    "obs-key-a-group": (lambda f: (f.__delitem__(f"{D1}/obs/ee_pos"), f.create_group(f"{D1}/obs/ee_pos")), ("demo_1", "obs/ee_pos")),
    "states-a-group": (lambda f: (f.__delitem__(f"{D1}/states"), f.create_group(f"{D1}/states")), ("demo_1", "states")),
    "huge-sparse-episode": (sparse_huge, ("demo_1", "obs/")),
    "huge-unwritten-episode": (lambda f: sparse_huge(f, contiguous=True), ("demo_1",)),
}  # fmt: skip
for name, (mutate, expect) in DATASET_BREAKS.items():
    case(f"dataset-{name}", info(mutate), "tiny.h5", *expect)

# The same broken files through the commands that read what `info` does not.
LK = ["--tracker", "lk", "--grid-size", "4", "--num-points", "8", "--quiet"]
for name in ("one-episode-lacks-a-view", "huge-sparse-episode", "has-actions-string", "nan-proprio"):
    mutate, expect = DATASET_BREAKS[name]
    case(f"annotate-{name}", lambda ws, m=mutate: ["annotate", str(edit(ws.dataset, m)), *LK], "tiny.h5", *expect)
case("annotate-truncated", lambda ws: ["annotate", str(truncate(ws.dataset, 0.5)), *LK], "tiny.h5")
TRAIN_POLICY = ["--policy", "bc", "--labeled-per-task", "1", "--max-steps", "1", "--batch-size", "2", "--no-tensorboard",
                "--quiet", "--precision", "fp32"]  # fmt: skip
for name in ("has-actions-string", "train-valid-overlap", "one-episode-lacks-a-view"):
    mutate, expect = DATASET_BREAKS[name]
    case(f"train-policy-{name}",
         lambda ws, m=mutate: ["train-policy", str(edit(ws.dataset, m)), "--out", ws.out("run"), *TRAIN_POLICY],
         "tiny.h5", *expect)  # fmt: skip


# --- malformed track sidecars --------------------------------------------------------------------

S0, S2 = "data/demo_0/agentview", "data/demo_2/eye_in_hand"


def sidecar_edit(mutate: Callable[[h5py.File], object]) -> Callable[[Workspace], Path]:
    return lambda ws: edit(ws.tracks, mutate)


def all_invisible(f: h5py.File) -> None:
    for demo in f["data"].values():
        for view in demo.values():
            view["vis"][...] = False


def nan_at(key: str, value: float) -> Callable[[h5py.File], None]:
    def fn(f: h5py.File) -> None:
        tracks = f[key][()]
        tracks[7, 3, 0] = value
        rewrite(f, key, tracks)

    return fn


def other_dataset(ws: Workspace) -> Path:
    """The sidecar, next to another dataset: same demo names and lengths, another collection."""

    def fn(f: h5py.File) -> None:
        env_args = json.loads(f["data"].attrs["env_args"])
        env_args["collect"]["seed"] = 7
        f["data"].attrs["env_args"] = json.dumps(env_args)

    edit(ws.dataset, fn)
    return ws.tracks


SIDECAR_BREAKS: dict[str, tuple[Callable[[Workspace], Path], tuple[str, ...]]] = {
    "truncated-half": (lambda ws: truncate(ws.tracks, 0.5), ()),
    "truncated-99": (lambda ws: truncate(ws.tracks, 0.99), ()),
    "truncated-to-100-bytes": (lambda ws: truncate(ws.tracks, 100), ()),
    "empty-file": (lambda ws: truncate(ws.tracks, 0), ()),
    "garbage": (lambda ws: garbage(ws.tracks), ()),
    "missing-view": (sidecar_edit(lambda f: f.__delitem__(S2)), ("demo_2", "eye_in_hand")),
    "missing-demo": (sidecar_edit(lambda f: f.__delitem__("data/demo_3")), ("demo_3",)),
    "extra-demo": (sidecar_edit(lambda f: f.copy(f["data/demo_0"], f["data"], name="demo_9")), ("demo_9",)),
    "missing-vis": (sidecar_edit(lambda f: f.__delitem__(f"{S2}/vis")), ("demo_2", "eye_in_hand", "vis")),
    "missing-tracks": (sidecar_edit(lambda f: f.__delitem__(f"{S0}/tracks")), ("demo_0", "agentview", "tracks")),
    "vis-short": (sidecar_edit(lambda f: rewrite(f, f"{S2}/vis", f[f"{S2}/vis"][:-1])), ("demo_2", "eye_in_hand", "vis")),
    "vis-wrong-points": (sidecar_edit(lambda f: rewrite(f, f"{S0}/vis", f[f"{S0}/vis"][:, :-4])), ("demo_0", "agentview", "vis")),
    "vis-uint8": (sidecar_edit(lambda f: rewrite(f, f"{S2}/vis", f[f"{S2}/vis"][()].astype(np.uint8))), ("demo_2", "eye_in_hand", "vis")),
    "vis-float": (sidecar_edit(lambda f: rewrite(f, f"{S0}/vis", f[f"{S0}/vis"][()].astype(np.float32))), ("demo_0", "agentview", "vis")),
    "vis-3d": (sidecar_edit(lambda f: rewrite(f, f"{S0}/vis", f[f"{S0}/vis"][()][..., None])), ("demo_0", "agentview", "vis")),
    "tracks-float64": (sidecar_edit(lambda f: rewrite(f, f"{S2}/tracks", f[f"{S2}/tracks"][()].astype(np.float64))), ("demo_2", "eye_in_hand", "tracks")),
    "tracks-3-coords": (sidecar_edit(lambda f: rewrite(f, f"{S0}/tracks", np.zeros((50, 48, 3), np.float32))), ("demo_0", "agentview", "tracks")),
    "tracks-2d": (sidecar_edit(lambda f: rewrite(f, f"{S0}/tracks", f[f"{S0}/tracks"][:, :, 0])), ("demo_0", "agentview", "tracks")),
    "tracks-short": (sidecar_edit(lambda f: rewrite(f, f"{S2}/tracks", f[f"{S2}/tracks"][:-5])), ("demo_2", "eye_in_hand", "tracks")),
    "tracks-nan": (sidecar_edit(nan_at(f"{S2}/tracks", np.nan)), ("demo_2", "eye_in_hand", "tracks")),
    "tracks-inf": (sidecar_edit(nan_at(f"{S2}/tracks", -np.inf)), ("demo_2", "eye_in_hand", "tracks")),
    "no-points": (sidecar_edit(lambda f: (rewrite(f, f"{S0}/tracks", np.zeros((50, 0, 2), np.float32)),
                                          rewrite(f, f"{S0}/vis", np.zeros((50, 0), bool)))), ("demo_0", "agentview")),
    "all-invisible": (sidecar_edit(all_invisible), ("vis",)),
    "one-view-invisible": (sidecar_edit(lambda f: f[f"{S2}/vis"].__setitem__(Ellipsis, False)), ("demo_2", "eye_in_hand", "vis")),
    "tracks-a-group": (sidecar_edit(lambda f: (f.__delitem__(f"{S0}/tracks"), f.create_group(f"{S0}/tracks"))), ("demo_0", "agentview", "tracks")),
    "no-data-group": (sidecar_edit(lambda f: f.__delitem__("data")), ("data",)),
    "no-tracker-attr": (sidecar_edit(lambda f: f.attrs.__delitem__("tracker")), ("tracker",)),
    "no-views-attr": (sidecar_edit(lambda f: f.attrs.__delitem__("views")), ("views",)),
    "views-not-json": (sidecar_edit(lambda f: f.attrs.__setitem__("views", "[agentview")), ("views",)),
    "views-not-a-list": (sidecar_edit(lambda f: f.attrs.__setitem__("views", '{"a": 1}')), ("views",)),
    "views-empty": (sidecar_edit(lambda f: f.attrs.__setitem__("views", "[]")), ("views",)),
    "views-unknown": (sidecar_edit(lambda f: f.attrs.__setitem__("views", '["agentview", "topview"]')), ("topview",)),
    "query-frame-out-of-range": (sidecar_edit(lambda f: f[S2].attrs.__setitem__("query_frame", 500)), ("demo_2", "eye_in_hand", "query_frame")),
    "no-query-frame": (sidecar_edit(lambda f: f[S2].attrs.__delitem__("query_frame")), ("demo_2", "eye_in_hand", "query_frame")),
    "no-queries": (sidecar_edit(lambda f: f.__delitem__(f"{S2}/queries")), ("demo_2", "eye_in_hand", "queries")),
    "kept-wrong-length": (sidecar_edit(lambda f: rewrite(f, f"{S2}/kept", f[f"{S2}/kept"][:-1])), ("demo_2", "eye_in_hand", "kept")),
    "fingerprint-of-another-dataset": (sidecar_edit(lambda f: f.attrs.__setitem__("source_fingerprint", "0" * 64)), ("source_fingerprint",)),
    "next-to-another-dataset": (other_dataset, ("source_fingerprint",)),
}  # fmt: skip


def viz_tracks(ws: Workspace, side: Path) -> list[str]:
    return ["viz", "tracks", str(ws.dataset), "--tracks", str(side), "--episode", "2", "--view", "eye_in_hand",
            "--out", ws.out("v.mp4")]  # fmt: skip


def eval_tracks(ws: Workspace, side: Path) -> list[str]:
    return ["eval-tracks", str(ws.tt), str(ws.dataset), "--split", "all", "--stride", "16", "--json", ws.out("e.json")]


def train_tracks(ws: Workspace, side: Path) -> list[str]:
    return ["train-tracks", str(ws.dataset), "--out", ws.out("run"), "--max-steps", "1", "--batch-size", "2",
            *TINY_TT, "--no-tensorboard", "--quiet", "--precision", "fp32"]  # fmt: skip


def viz_predict(ws: Workspace, side: Path) -> list[str]:
    return ["viz", "predict", str(ws.tt), str(ws.dataset), "--episode", "2", "--view", "eye_in_hand",
            "--out", ws.out("p.mp4")]  # fmt: skip


SIDECAR_COMMANDS = {"viz-tracks": viz_tracks, "eval-tracks": eval_tracks, "train-tracks": train_tracks,
                    "viz-predict": viz_predict}  # fmt: skip
# Every break through `viz tracks`; the ones each other reader must see too through it.
SIDECAR_ALSO = {
    "eval-tracks": ["truncated-half", "empty-file", "missing-view", "vis-short", "vis-uint8", "tracks-nan",
                    "all-invisible", "one-view-invisible", "missing-demo", "views-unknown",
                    "fingerprint-of-another-dataset", "next-to-another-dataset"],
    "train-tracks": ["truncated-half", "garbage", "missing-view", "vis-short", "vis-float", "tracks-inf",
                     "all-invisible", "extra-demo", "tracks-short", "next-to-another-dataset"],
    "viz-predict": ["truncated-99", "missing-vis", "tracks-nan", "one-view-invisible"],
}  # fmt: skip
for name, (breaker, expect) in SIDECAR_BREAKS.items():
    commands = ["viz-tracks"] + [c for c, names in SIDECAR_ALSO.items() if name in names]
    for command in commands:
        run = SIDECAR_COMMANDS[command]
        case(f"sidecar-{name}-{command}", lambda ws, b=breaker, r=run: r(ws, b(ws)), "tiny.tracks.h5", *expect)


# --- malformed checkpoints -----------------------------------------------------------------------


def config_edit(which: str, fn: Callable[[dict], object]) -> Callable[[Workspace], Path]:
    def build(ws: Workspace) -> Path:
        folder = getattr(ws, which)
        config = json.loads((folder / "config.json").read_text())
        fn(config)
        (folder / "config.json").write_text(json.dumps(config))
        return folder

    return build


def file_edit(which: str, name: str, fn: Callable[[Path], object]) -> Callable[[Workspace], Path]:
    def build(ws: Workspace) -> Path:
        folder = getattr(ws, which)
        fn(folder / name)
        return folder

    return build


def nan_weights(path: Path) -> None:
    import safetensors.torch
    import torch

    state = safetensors.torch.load_file(str(path))
    key = next(k for k, v in state.items() if v.is_floating_point() and v.numel() > 1)
    state[key][0] = float("nan")
    with safetensors.safe_open(str(path), framework="pt") as f:
        metadata = f.metadata()
    safetensors.torch.save_file({k: v.contiguous() for k, v in state.items()}, str(path), metadata=metadata)
    assert torch.isnan(safetensors.torch.load_file(str(path))[key]).any()


def set_in(keys: tuple[str, ...], value: object) -> Callable[[dict], None]:
    def fn(config: dict) -> None:
        for key in keys[:-1]:
            config = config[key]
        config[keys[-1]] = value

    return fn


def drop(*keys: str) -> Callable[[dict], None]:
    def fn(config: dict) -> None:
        for key in keys[:-1]:
            config = config[key]
        del config[keys[-1]]

    return fn


# (what breaks, the file its message must name, the key)
CKPT_BREAKS: dict[str, tuple[Callable[[str], Callable[[Workspace], Path]], str, str]] = {
    "config-truncated": (lambda w: file_edit(w, "config.json", lambda p: truncate(p, 0.5)), "config.json", ""),
    "config-empty": (lambda w: file_edit(w, "config.json", lambda p: truncate(p, 0)), "config.json", ""),
    "config-a-list": (lambda w: file_edit(w, "config.json", lambda p: p.write_text("[1, 2]")), "config.json", ""),
    "config-not-utf8": (lambda w: file_edit(w, "config.json", lambda p: p.write_bytes(b"\xff\xfe{")), "config.json", ""),
    "no-model-type": (lambda w: config_edit(w, drop("model_type")), "config.json", "model_type"),
    "no-model-config": (lambda w: config_edit(w, drop("model_config")), "config.json", "model_config"),
    "model-config-unknown-field": (lambda w: config_edit(w, set_in(("model_config", "nope"), 1)), "config.json", "nope"),
    "model-config-bad-type": (lambda w: config_edit(w, set_in(("model_config", "dim"), "wide")), "config.json", "dim"),
    "no-text-encoder": (lambda w: config_edit(w, drop("text_encoder")), "config.json", "text_encoder"),
    "no-dataset": (lambda w: config_edit(w, drop("dataset")), "config.json", "dataset"),
    "weights-truncated": (lambda w: file_edit(w, "model.safetensors", lambda p: truncate(p, 0.5)), "model.safetensors", ""),
    "weights-empty": (lambda w: file_edit(w, "model.safetensors", lambda p: truncate(p, 0)), "model.safetensors", ""),
    "weights-missing": (lambda w: file_edit(w, "model.safetensors", Path.unlink), "model.safetensors", ""),
    "weights-nan": (lambda w: file_edit(w, "model.safetensors", nan_weights), "model.safetensors", ""),
}  # fmt: skip
POLICY_ONLY = {
    "no-normalization": (lambda w: config_edit(w, drop("normalization")), "config.json", "normalization"),
    "no-env": (lambda w: config_edit(w, drop("env")), "config.json", "env"),
    "no-views": (lambda w: config_edit(w, drop("views")), "config.json", "views"),
}  # fmt: skip


def annotated(ws: Workspace) -> str:
    """The dataset, with its sidecar copied next to it."""
    ws.tracks  # noqa: B018
    return str(ws.dataset)


def ckpt_command(command: str) -> Callable[[Workspace, Path], list[str]]:
    return {
        "eval-tracks": lambda ws, ck: ["eval-tracks", str(ck), annotated(ws), "--split", "all", "--stride", "16",
                                       "--json", ws.out("e.json")],
        "viz-predict": lambda ws, ck: ["viz", "predict", str(ck), annotated(ws), "--out", ws.out("p.mp4")],
        "eval": lambda ws, ck: ["eval", str(ck), "--episodes", "1", "--horizon", "2", "--out", ws.out("e.json")],
        "eval-offline": lambda ws, ck: ["eval-offline", str(ck), str(ws.dataset), "--split", "all", "--quiet",
                                        "--json", ws.out("o.json")],
    }[command]  # fmt: skip


CKPT_RUNS = [
    ("eval-tracks", "tt", CKPT_BREAKS),
    ("viz-predict", "tt", {k: CKPT_BREAKS[k] for k in ("config-truncated", "weights-truncated", "no-text-encoder")}),
    # eval-offline reads neither the env nor the training tasks: without them a checkpoint still evaluates
    ("eval-offline", "policy", {k: v for k, v in {**CKPT_BREAKS, **POLICY_ONLY}.items() if k not in ("no-dataset", "no-env")}),
    ("eval", "policy", {k: v for k, v in {**CKPT_BREAKS, **POLICY_ONLY}.items() if k != "no-dataset"}),
]  # fmt: skip
for command, which, breaks in CKPT_RUNS:
    for name, (breaker, file, key) in breaks.items():
        expect = (file, key) if key else (file,)
        build, run = breaker(which), ckpt_command(command)
        case(f"ckpt-{which}-{name}-{command}", lambda ws, b=build, r=run: r(ws, b(ws)),
             *expect)  # fmt: skip


# --- bad command lines ---------------------------------------------------------------------------

COLLECT = ["--tasks", "reach", "--episodes-per-task", "1", "--labeled-per-task", "0", "--image-size", "16", "--quiet"]


def collect_with(*flags: str) -> Callable[[Workspace], list[str]]:
    def build(ws: Workspace) -> list[str]:
        base = dict(zip(COLLECT[:-1:2], COLLECT[1:-1:2], strict=True))
        base.update(dict(zip(flags[::2], flags[1::2], strict=True)))
        return ["collect", *[x for kv in base.items() for x in kv], "--quiet", "--out", ws.out("c.h5")]

    return build


COLLECT_FLAGS = [
    (("--tasks", ""), "--tasks"), (("--tasks", ","), "--tasks"), (("--tasks", " , "), "--tasks"),
    (("--tasks", "reach,reach"), "reach"), (("--tasks", "fly"), "fly"),
    (("--image-size", "0"), "--image-size"), (("--image-size", "-16"), "--image-size"),
    (("--episodes-per-task", "0"), "--episodes-per-task"), (("--episodes-per-task", "-1"), "--episodes-per-task"),
    (("--labeled-per-task", "-1"), "--labeled-per-task"), (("--labeled-per-task", "2"), "--labeled-per-task"),
    (("--valid-fraction", "1.5"), "--valid-fraction"), (("--valid-fraction", "nan"), "--valid-fraction"),
    (("--valid-fraction", "-0.1"), "--valid-fraction"), (("--max-steps", "0"), "--max-steps"),
    (("--workers", "0"), "--workers"), (("--workers", "-2"), "--workers"), (("--seed", "-1"), "--seed"),
    (("--env", "nope"), "nope"), (("--image-size", "abc"), "--image-size"),
]  # fmt: skip
for flags, expect in COLLECT_FLAGS:
    case(f"cli-collect{''.join(flags).replace(' ', '_') or '-empty'}", collect_with(*flags), expect)
case("cli-collect-suite-unknown", lambda ws: ["collect", "--suite", "mw99", "--out", ws.out("c.h5"), "--quiet"], "mw99")

ANNOTATE = ["--grid-size", "4", "--num-points", "8", "--quiet"]


def annotate_with(*flags: str) -> Callable[[Workspace], list[str]]:
    def build(ws: Workspace) -> list[str]:
        base = dict(zip(ANNOTATE[:-1:2], ANNOTATE[1:-1:2], strict=True))
        base.update(dict(zip(flags[::2], flags[1::2], strict=True)))
        return ["annotate", str(ws.dataset), *[x for kv in base.items() for x in kv], "--quiet"]

    return build


ANNOTATE_FLAGS = [
    (("--tracker", "nope"), "nope"), (("--tracker", "lk", "--param", "nope=1"), "nope"),
    (("--tracker", "lk", "--param", "win_size=4"), "win_size"), (("--tracker", "lk", "--param", "win_size=abc"), "win_size"),
    (("--param", "depth_abs_tol"), "--param"), (("--tracker", "sim", "--param", "win_size=15"), "win_size"),
    (("--views", "nope"), "nope"), (("--views", ""), "--views"), (("--views", ","), "--views"),
    (("--views", "agentview,agentview"), "agentview"),
    (("--grid-size", "0"), "--grid-size"), (("--grid-size", "-3"), "--grid-size"), (("--num-points", "0"), "--num-points"),
    (("--noise-std", "-1"), "--noise-std"), (("--noise-std", "inf"), "--noise-std"),
    (("--variance-threshold", "nan"), "--variance-threshold"), (("--variance-threshold", "-1"), "--variance-threshold"),
    (("--workers", "0"), "--workers"), (("--seed", "-1"), "--seed"),
]  # fmt: skip
for flags, expect in ANNOTATE_FLAGS:
    case(f"cli-annotate{''.join(flags).replace(' ', '_')}", annotate_with(*flags), expect)
case("cli-annotate-out-is-the-dataset",
     lambda ws: ["annotate", str(ws.dataset), "--out", str(ws.dataset), "--overwrite", *ANNOTATE], "tiny.h5")  # fmt: skip
case("cli-annotate-sim-without-states-later",
     lambda ws: ["annotate", str(edit(ws.dataset, lambda f: f.__delitem__(f"{D2}/states"))), *ANNOTATE],
     "tiny.h5", "demo_2", "states")  # fmt: skip


def train_tracks_with(*flags: str) -> Callable[[Workspace], list[str]]:
    def build(ws: Workspace) -> list[str]:
        ws.tracks  # noqa: B018
        return [*train_tracks(ws, ws.tracks), *flags]

    return build


TRAIN_TRACKS_FLAGS = [
    (("--epochs", "0"), "--epochs"), (("--max-steps", "0"), "--max-steps"), (("--max-steps", "-5"), "--max-steps"),
    (("--batch-size", "0"), "--batch-size"), (("--lr", "0"), "--lr"), (("--lr", "-1e-3"), "--lr"),
    (("--lr", "nan"), "--lr"), (("--num-workers", "-1"), "--num-workers"),
    (("--max-train-episodes", "0"), "--max-train-episodes"), (("--views", "nope"), "nope"), (("--views", ","), "--views"),
    (("--preset", "nope"), "nope"), (("--set", "nope=1"), "nope"), (("--warmup-epochs", "-1"), "--warmup-epochs"),
    (("--set", "dim"), "--set"), (("--seed", "-1"), "--seed"),
]  # fmt: skip
for flags, expect in TRAIN_TRACKS_FLAGS:
    case(f"cli-train-tracks{''.join(flags).replace(' ', '_')}", train_tracks_with(*flags), expect)


def train_policy_with(*flags: str) -> Callable[[Workspace], list[str]]:
    return lambda ws: ["train-policy", str(ws.dataset), "--out", ws.out("run"), *TRAIN_POLICY, *flags]


TRAIN_POLICY_FLAGS = [
    (("--labeled-per-task", "0"), "--labeled-per-task"), (("--labeled-per-task", "-2"), "--labeled-per-task"),
    (("--policy", "nope"), "nope"), (("--policy", "atm", "--tracks-ckpt", "missing"), "missing"),
    (("--upstream", "nope=somewhere"), "nope"), (("--batch-size", "0"), "--batch-size"),
    (("--epochs", "-1"), "--epochs"), (("--set", "nope=1"), "nope"),
]  # fmt: skip
for flags, expect in TRAIN_POLICY_FLAGS:
    case(f"cli-train-policy{''.join(flags).replace(' ', '_')}", train_policy_with(*flags), expect)


def eval_with(*flags: str) -> Callable[[Workspace], list[str]]:
    return lambda ws: ["eval", str(ws.policy), "--episodes", "1", "--horizon", "2", "--out", ws.out("e.json"), *flags]


EVAL_FLAGS = [
    (("--episodes", "0"), "--episodes"), (("--episodes", "-3"), "--episodes"), (("--horizon", "0"), "--horizon"),
    (("--workers", "0"), "--workers"), (("--videos", "-1"), "--videos"), (("--tasks", ","), "--tasks"),
    (("--tasks", ""), "--tasks"), (("--tasks", "fly"), "fly"), (("--seed", "-1"), "--seed"),
]  # fmt: skip
for flags, expect in EVAL_FLAGS:
    case(f"cli-eval{''.join(flags).replace(' ', '_') or '-empty'}", eval_with(*flags), expect)
case("cli-eval-offline-split-unknown",
     lambda ws: ["eval-offline", str(ws.policy), str(ws.dataset), "--split", "nope", "--quiet"], "nope")  # fmt: skip


def eval_tracks_with(*flags: str) -> Callable[[Workspace], list[str]]:
    def build(ws: Workspace) -> list[str]:
        ws.tracks  # noqa: B018
        return [*eval_tracks(ws, ws.tracks), *flags]

    return build


EVAL_TRACKS_FLAGS = [
    (("--stride", "0"), "--stride"), (("--stride", "-4"), "--stride"), (("--max-episodes", "0"), "--max-episodes"),
    (("--split", "nope"), "nope"), (("--views", "nope"), "nope"), (("--views", ","), "--views"),
]  # fmt: skip
for flags, expect in EVAL_TRACKS_FLAGS:
    case(f"cli-eval-tracks{''.join(flags).replace(' ', '_')}", eval_tracks_with(*flags), expect)


def viz_tracks_with(*flags: str) -> Callable[[Workspace], list[str]]:
    def build(ws: Workspace) -> list[str]:
        return [*viz_tracks(ws, ws.tracks), *flags]

    return build


VIZ_TRACKS_FLAGS = [
    (("--view", "nope"), "nope"), (("--episode", "99"), "99"), (("--episode", "-1"), "-1"),
    (("--max-points", "0"), "--max-points"), (("--fps", "0"), "--fps"), (("--tail", "-1"), "--tail"),
]  # fmt: skip
for flags, expect in VIZ_TRACKS_FLAGS:
    case(f"cli-viz-tracks{''.join(flags).replace(' ', '_')}", viz_tracks_with(*flags), expect)


def viz_predict_with(*flags: str) -> Callable[[Workspace], list[str]]:
    def build(ws: Workspace) -> list[str]:
        ws.tracks  # noqa: B018
        return [*viz_predict(ws, ws.tracks), *flags]

    return build


VIZ_PREDICT_FLAGS = [
    (("--num-points", "0"), "--num-points"),
    (("--view", "nope"), "nope"),
    (("--episode", "99"), "99"),
]  # fmt: skip
for flags, expect in VIZ_PREDICT_FLAGS:
    case(f"cli-viz-predict{''.join(flags).replace(' ', '_')}", viz_predict_with(*flags), expect)


def video_folder(ws: Workspace) -> str:
    from anytraj.viz.tracks import write_video

    folder = ws.root / "videos"
    folder.mkdir()
    write_video(np.zeros((4, 32, 32, 3), np.uint8), folder / "a.mp4")
    (folder / "a.txt").write_text("reach the goal\n")
    return str(folder)


IMPORT_VIDEOS_FLAGS = [
    (("--image-size", "0"), "--image-size"), (("--max-frames", "0"), "--max-frames"), (("--view", "a/b"), "--view"),
    (("--view", ""), "--view"),
]  # fmt: skip
for flags, expect in IMPORT_VIDEOS_FLAGS:
    case(f"cli-import-videos{''.join(flags).replace(' ', '_') or '-empty'}",
         lambda ws, flags=flags: ["import-videos", video_folder(ws), "--out", ws.out("v.h5"), *flags], expect)  # fmt: skip
case("cli-import-videos-missing-folder", lambda ws: ["import-videos", ws.out("none"), "--out", ws.out("v.h5")], "none")

BENCHMARK = ["--preset", "tiny", "--quiet"]
BENCHMARK_FLAGS = [
    (("--seeds", "0"), "seeds"), (("--workers", "0"), "workers"), (("--preset", "nope"), "nope"),
    (("--tasks", ","), "--tasks"), (("--tasks", ""), "--tasks"), (("--methods", ""), "--methods"),
    (("--set", "nope=1"), "nope"), (("--ablations", "nope"), "nope"),
]  # fmt: skip
for flags, expect in BENCHMARK_FLAGS:
    case(f"cli-benchmark{''.join(flags).replace(' ', '_') or '-empty'}",
         lambda ws, flags=flags: ["benchmark", "--out", ws.out("bench"), *BENCHMARK, *flags], expect)  # fmt: skip

BENCH_ARGVS = [
    (["collect", "--episodes-per-task", "0"], "--episodes-per-task"), (["collect", "--workers", "0"], "--workers"),
    (["collect", "--tasks", ","], "--tasks"), (["collect", "--image-size", "0"], "--image-size"),
    (["tracking", "--episodes", "0"], "--episodes"), (["tracking", "--grid", "0"], "--grid"),
    (["tracks", "--repeats", "0"], "--repeats"), (["policy", "--repeats", "0"], "--repeats"),
]  # fmt: skip
for argv, expect in BENCH_ARGVS:
    case(f"cli-bench-{'-'.join(argv).replace(',', 'comma')}",
         lambda ws, argv=argv: ["bench", *argv, "--out", ws.out("bench.md"),
                                *(["--dataset", str(ws.dataset)] if argv[0] == "tracking" else [])], expect)  # fmt: skip


# --- Reliability II: what the external fuzz campaign found accepted, or refused with a traceback ----


def frames(size: tuple[int, int], demos: tuple[str, ...] = (D0, D1, D2, "data/demo_3"),
           views: tuple[str, ...] = ("agentview", "eye_in_hand")) -> Callable[[h5py.File], None]:  # fmt: skip
    """Replace the frames of `views` in `demos` by black ones of `size` (H, W), the same length."""

    def fn(f: h5py.File) -> None:
        for demo in demos:
            for view in views:
                key = f"{demo}/obs/{view}_rgb"
                rewrite(f, key, np.zeros((len(f[key]), *size, 3), np.uint8))

    return fn


def with_tracks(ws: Workspace, mutate: Callable[[h5py.File], object]) -> Path:
    """The dataset broken by `mutate`, with its (still matching) sidecar next to it."""
    ws.tracks  # noqa: B018
    return edit(ws.dataset, mutate)


def train_tracks_on(mutate: Callable[[h5py.File], object]) -> Callable[[Workspace], list[str]]:
    def build(ws: Workspace) -> list[str]:
        with_tracks(ws, mutate)
        return train_tracks(ws, ws.tracks)

    return build


def train_policy_on(mutate: Callable[[h5py.File], object], policy: str = "bc") -> Callable[[Workspace], list[str]]:
    def build(ws: Workspace) -> list[str]:
        edit(ws.dataset, mutate)
        return ["train-policy", str(ws.dataset), "--out", ws.out("run"), *TRAIN_POLICY, "--policy", policy]

    return build


def empty(split: str) -> Callable[[h5py.File], None]:
    return lambda f: rewrite(f, f"mask/{split}", np.array([], dtype="S1"))


# Episodes whose frames differ in size, and empty splits: a traceback from the training loop before.
case("train-tracks-one-episode-smaller-frames", train_tracks_on(frames((32, 32), (D1,))),
     "tiny.h5", "demo_1", "obs/agentview_rgb", "64x64")  # fmt: skip
case("train-tracks-one-view-smaller-frames", train_tracks_on(frames((32, 32), views=("eye_in_hand",))),
     "tiny.h5", "demo_0", "obs/eye_in_hand_rgb")  # fmt: skip
case("train-tracks-last-episode-larger-frames", train_tracks_on(frames((96, 96), ("data/demo_3",))),
     "tiny.h5", "demo_3", "obs/agentview_rgb")  # fmt: skip
case("train-policy-labeled-episode-larger-frames", train_policy_on(frames((96, 96), (D2,))),
     "tiny.h5", "demo_2", "obs/agentview_rgb")  # fmt: skip
case("train-tracks-empty-train-split", train_tracks_on(empty("train")), "tiny.h5", "mask/train", "empty")
case("train-tracks-empty-train-split-no-valid",
     train_tracks_on(lambda f: (empty("train")(f), f.__delitem__("mask/valid"))), "tiny.h5", "mask/train")  # fmt: skip
case("train-policy-empty-labeled-split", train_policy_on(empty("labeled")), "tiny.h5", "mask/labeled", "empty")
case("eval-tracks-empty-valid-split",
     lambda ws: [*eval_tracks(ws, ws.tracks), "--split", "valid"], "tiny.h5", "mask/valid", "empty")  # fmt: skip
case("eval-offline-empty-valid-split",
     lambda ws: ["eval-offline", str(ws.policy), str(ws.dataset), "--split", "valid", "--quiet"],
     "tiny.h5", "mask/valid", "empty")  # fmt: skip


# Text that is not UTF-8, episode names that are not demo_<int>, simulator states of the wrong width:
# raw library text, or a message without the file and episode, before.
def text_attr(key: str, value: bytes, vlen: bool = False) -> Callable[[h5py.File], None]:
    """`key` ("group:attr") set to bytes that are not UTF-8: fixed-length, or a UTF-8-tagged string (vlen)."""
    group, attr = key.split(":")

    def fn(f: h5py.File) -> None:
        if vlen:
            f[group].attrs.create(attr, value, dtype=h5py.string_dtype("utf-8"))
        else:
            f[group].attrs[attr] = np.bytes_(value)

    return fn


def renamed(new: str, old: str = "demo_3") -> Callable[[h5py.File], None]:
    """Episode `old` renamed to `new`, in data/ and in every split (so that only the name is wrong)."""

    def fn(f: h5py.File) -> None:
        f.move(f"data/{old}", f"data/{new}")
        for split in list(f["mask"]):
            names = list(f["mask"][split][()])
            if old.encode() in names:
                rewrite(f, f"mask/{split}", np.array([new.encode() if n == old.encode() else n for n in names]))

    return fn


def states_width(S: int, demos: tuple[str, ...]) -> Callable[[h5py.File], None]:
    def fn(f: h5py.File) -> None:
        for demo in demos:
            rewrite(f, f"{demo}/states", np.zeros((len(f[f"{demo}/states"]), S)))

    return fn


ALL = (D0, D1, D2, "data/demo_3")
RELIABILITY_BREAKS: dict[str, tuple[Callable[[h5py.File], object], tuple[str, ...]]] = {
    "instruction-not-utf8": (text_attr(f"{D1}:instruction", b"\xff\xfepick"), ("demo_1", "instruction", "UTF-8")),
    "task-not-utf8-vlen": (text_attr(f"{D2}:task", b"re\xe9ch", vlen=True), ("demo_2", "task", "UTF-8")),
    "extra-demo-attr-not-utf8": (text_attr(f"{D1}:note", b"\x80"), ("demo_1", "note", "UTF-8")),
    "sim-attr-not-utf8": (text_attr(f"{D2}/sim:cameras", b"agentview=\xff"), ("demo_2", "sim/cameras", "UTF-8")),
    "states-spec-not-utf8": (text_attr(f"{D1}/states:spec", b"\xc3\x28"), ("demo_1", "states/spec", "UTF-8")),
    "data-attr-not-utf8": (text_attr("data:anytraj_version", b"0.\xff"), ("data", "anytraj_version", "UTF-8")),
    "split-name-not-utf8": (lambda f: rewrite(f, "mask/train", np.array([b"demo_0", b"demo_\xff"])), ("mask/train", "UTF-8")),
    "demo-named-episode": (renamed("episode_3"), ("data/episode_3", "demo_<int>")),
    "demo-named-demo-x": (renamed("demo_x"), ("data/demo_x", "demo_<int>")),
    "demo-leading-zero": (renamed("demo_03"), ("data/demo_03", "demo_<int>")),
    "demo-negative": (renamed("demo_-3"), ("data/demo_-3", "demo_<int>")),
    "demo-trailing-space": (renamed("demo_3 "), ("data/demo_3 ", "demo_<int>")),
    "states-one-episode-wider": (states_width(40, (D1,)), ("demo_1", "states", "39")),
    "states-one-episode-narrower": (states_width(12, ("data/demo_3",)), ("demo_3", "states", "12")),
    "states-one-column": (states_width(1, (D2,)), ("demo_2", "states")),
    "extrinsics-nan": (lambda f: f[f"{D1}/sim/agentview/extrinsics"].__setitem__((3, 0, 0), np.nan), ("demo_1", "sim/agentview/extrinsics", "finite")),
    "extrinsics-inf": (lambda f: f[f"{D2}/sim/eye_in_hand/extrinsics"].__setitem__((0, 2, 3), np.inf), ("demo_2", "sim/eye_in_hand/extrinsics", "finite")),
    "intrinsics-nan": (lambda f: f[f"{D1}/sim/agentview/intrinsics"].__setitem__((0, 0), np.nan), ("demo_1", "sim/agentview/intrinsics", "finite")),
    "scene-nan": (lambda f: f[f"{D2}/sim/scene/body_pos"].__setitem__((1, 1), np.nan), ("demo_2", "sim/scene/body_pos", "finite")),
    "extrinsics-3x4": (lambda f: rewrite(f, f"{D1}/sim/agentview/extrinsics", np.zeros((66, 3, 4))), ("demo_1", "sim/agentview/extrinsics", "(66, 4, 4)")),
    "intrinsics-4x4": (lambda f: rewrite(f, f"{D2}/sim/agentview/intrinsics", np.eye(4)), ("demo_2", "sim/agentview/intrinsics", "(3, 3)")),
}  # fmt: skip
for name, (mutate, expect) in RELIABILITY_BREAKS.items():
    case(f"dataset-{name}", info(mutate), "tiny.h5", *expect)
SIM = ["--grid-size", "4", "--num-points", "8", "--quiet"]
for name in ("instruction-not-utf8", "demo-named-demo-x", "sim-attr-not-utf8", "extrinsics-nan"):
    mutate, expect = RELIABILITY_BREAKS[name]
    case(f"annotate-{name}", lambda ws, m=mutate: ["annotate", str(edit(ws.dataset, m)), *SIM], "tiny.h5", *expect)
case("annotate-sim-states-all-wider", lambda ws: ["annotate", str(edit(ws.dataset, states_width(40, ALL))), *SIM],
     "tiny.h5", "demo_0", "states", "39")  # fmt: skip
case("train-tracks-demo-named-demo-x", train_tracks_on(renamed("demo_x")), "tiny.h5", "data/demo_x")
case("train-policy-instruction-not-utf8", train_policy_on(text_attr(f"{D0}:instruction", b"\xff")),
     "tiny.h5", "demo_0", "instruction")  # fmt: skip


# HDF5 links: a missing target read as "found a group"; one to a file outside the folder followed silently.
def link(key: str, target: str, path: str = "/x", make: str | None = None) -> Callable[[Workspace], Path]:
    """Replace `key` of the dataset by an external link to `target`:`path`; `make` (a path relative to the
    case's folder) first gets a file holding the data that was there as /x."""

    def build(ws: Workspace) -> Path:
        def fn(f: h5py.File) -> None:
            if make is not None:
                with h5py.File(ws.root / make, "w") as g:
                    f.copy(f[key], g, name="x")
            del f[key]
            f[key] = h5py.ExternalLink(target, path)

        return edit(ws.dataset, fn)

    return build


def outside(ws: Workspace, name: str = "outside.h5") -> str:
    return str(ws.root.parent / name)


LINK_BREAKS: dict[str, tuple[Callable[[Workspace], Path], tuple[str, ...]]] = {
    "external-link-missing-file": (link(f"{D1}/obs/ee_pos", "missing.h5"), ("data/demo_1/obs/ee_pos", "missing.h5", "does not exist")),
    "external-link-missing-object": (link(f"{D1}/states", "part.h5", "/nope", make="part.h5"), ("data/demo_1/states", "part.h5", "/nope")),
    "external-link-missing-demo-file": (link("data/demo_3", "demos/demo_3.h5"), ("data/demo_3", "demo_3.h5", "does not exist")),
    "external-link-missing-split-file": (link("mask/train", "splits.h5"), ("mask/train", "splits.h5")),
    "soft-link-dangling": (lambda ws: edit(ws.dataset, lambda f: (f.__delitem__(f"{D1}/states"), f.__setitem__(f"{D1}/states", h5py.SoftLink("/nowhere")))), ("data/demo_1/states", "/nowhere")),
    "external-link-outside-absolute": (lambda ws: link(f"{D1}/obs/ee_pos", outside(ws), make="../outside.h5")(ws), ("data/demo_1/obs/ee_pos", "outside.h5", "outside")),
    "external-link-outside-relative": (link(f"{D2}/actions", "../outside.h5", make="../outside.h5"), ("data/demo_2/actions", "../outside.h5", "outside")),
    "external-link-outside-whole-demo": (lambda ws: link("data/demo_3", outside(ws, "demo.h5"), make="../demo.h5")(ws), ("data/demo_3", "demo.h5", "outside")),
    "external-link-to-etc": (link(f"{D1}/obs/ee_pos", "/etc/hostname"), ("data/demo_1/obs/ee_pos", "/etc/hostname", "outside")),
}  # fmt: skip
for name, (breaker, expect) in LINK_BREAKS.items():
    case(f"dataset-{name}", lambda ws, b=breaker: ["info", str(b(ws))], "tiny.h5", *expect)
case("annotate-external-link-outside",
     lambda ws: ["annotate", str(LINK_BREAKS["external-link-outside-relative"][0](ws)), *LK], "tiny.h5", "outside")  # fmt: skip
case("train-policy-external-link-missing",
     lambda ws: ["train-policy", str(link(f"{D0}/actions", "gone.h5")(ws)), "--out", ws.out("run"), *TRAIN_POLICY],
     "tiny.h5", "data/demo_0/actions", "gone.h5")  # fmt: skip


def sidecar_link(key: str, target: str, make: bool) -> Callable[[Workspace], Path]:
    def build(ws: Workspace) -> Path:
        def fn(f: h5py.File) -> None:
            if make:
                with h5py.File(ws.root.parent / "tracks.h5", "w") as g:
                    f.copy(f[key], g, name="x")
            del f[key]
            f[key] = h5py.ExternalLink(target, "/x")

        return edit(ws.tracks, fn)

    return build


for name, breaker, expect in [
    ("external-link-outside", sidecar_link(f"{S2}/tracks", "../tracks.h5", True), "outside"),
    ("external-link-missing", sidecar_link(f"{S0}/vis", "vis.h5", False), "does not exist"),
]:
    case(f"sidecar-{name}-viz-tracks", lambda ws, b=breaker: viz_tracks(ws, b(ws)), "tiny.tracks.h5", expect)


# Images the models cannot read (odd sizes, not square), and a legacy sidecar of another dataset: accepted.
case("train-tracks-frames-not-a-patch-multiple", train_tracks_on(frames((60, 60))),
     "tiny.h5", "obs/agentview_rgb", "patch_size")  # fmt: skip
case("train-tracks-frames-72px", train_tracks_on(frames((72, 72))), "tiny.h5", "obs/agentview_rgb", "patch_size 16")
case(
    "train-tracks-frames-not-square",
    train_tracks_on(frames((64, 48))),
    "tiny.h5",
    "demo_0",
    "obs/agentview_rgb",
    "square",
)
case("train-tracks-frames-tall", train_tracks_on(frames((80, 64))), "tiny.h5", "demo_0", "square")
case("train-policy-frames-not-square", train_policy_on(frames((64, 48))), "tiny.h5", "demo_0", "square")
case("train-policy-atm-frames-not-a-patch-multiple",
     lambda ws: ["train-policy", str(edit(ws.dataset, frames((60, 60)))), "--out", ws.out("run"), *TRAIN_POLICY,
                 "--tracks-ckpt", str(ws.tt)],
     "tiny.h5", "obs/agentview_rgb", "patch_size")  # fmt: skip


def legacy_sidecar(source: str, other: bool = True) -> Callable[[Workspace], Path]:
    """A sidecar written before fingerprints (none recorded), made from `source`, next to tiny.h5 (whose
    collection seed `other` changes)."""

    def build(ws: Workspace) -> Path:
        edit(ws.tracks, lambda f: (f.attrs.__delitem__("source_fingerprint"), f.attrs.__setitem__("source", source)))
        if other:
            other_dataset(ws)
        return ws.tracks

    return build


for name, breaker in [("legacy-of-another-dataset", legacy_sidecar("mw10.h5")),
                      ("legacy-of-another-file-same-content", legacy_sidecar("copy.h5", other=False))]:  # fmt: skip
    for command in ("viz-tracks", "eval-tracks", "train-tracks"):
        case(f"sidecar-{name}-{command}", lambda ws, b=breaker, r=SIDECAR_COMMANDS[command]: r(ws, b(ws)),
             "tiny.tracks.h5", "source", "tiny.h5")  # fmt: skip


# A dataset file given where a checkpoint folder is expected: "folder ... does not exist" before.
for command in ("eval-tracks", "viz-predict", "eval", "eval-offline"):
    run = ckpt_command(command)
    case(f"ckpt-a-dataset-file-{command}", lambda ws, r=run: r(ws, ws.dataset),
         "tiny.h5", "is a file", "config.json", "model.safetensors")  # fmt: skip
case("ckpt-a-dataset-file-train-policy-tracks-ckpt",
     lambda ws: ["train-policy", str(ws.dataset), "--out", ws.out("run"), *TRAIN_POLICY, "--policy", "atm",
                 "--tracks-ckpt", str(ws.dataset)],
     "--tracks-ckpt", "tiny.h5", "is a file")  # fmt: skip
case("ckpt-a-dataset-file-upstream",
     lambda ws: ["train-policy", str(ws.dataset), "--out", ws.out("run"), *TRAIN_POLICY, "--policy", "atm",
                 "--upstream", f"track_transformer={ws.dataset}"],
     "--upstream track_transformer", "tiny.h5", "is a file")  # fmt: skip


# ----------------------------------------------------------------------------- the runner


class _Timeout(BaseException):
    pass


def _snapshot(root: Path) -> dict[str, str | None]:
    """Every path under root: files with their sha256, folders with None."""
    found: dict[str, str | None] = {}
    for path in sorted(root.rglob("*")):
        rel = str(path.relative_to(root))
        found[rel] = hashlib.sha256(path.read_bytes()).hexdigest() if path.is_file() else None
    return found


def _tally(record: dict) -> None:
    path = os.environ.get("ANYTRAJ_FUZZ_TALLY")
    if path:
        with open(path, "a") as f:
            f.write(json.dumps(record) + "\n")


def _params() -> list:
    return [pytest.param(c, id=c.id, marks=[pytest.mark.xfail(strict=False, reason=c.xfail)] if c.xfail else [])
            for c in CASES]  # fmt: skip


def test_there_are_enough_cases():
    assert len(CASES) >= 100


@pytest.mark.parametrize("fuzz", _params())
def test_bad_input_is_refused_cleanly(fuzz: Case, sources, tmp_path, capsys, monkeypatch):
    root = tmp_path / "ws"
    root.mkdir()
    monkeypatch.chdir(root)  # any default output path lands in the case's folder
    argv = fuzz.build(Workspace(root, sources))
    before = _snapshot(root)
    capsys.readouterr()
    rc, error = None, None
    timeout = float(os.environ.get("ANYTRAJ_FUZZ_TIMEOUT", 0))
    if timeout:

        def stop(*_: object) -> None:
            raise _Timeout

        signal.signal(signal.SIGALRM, stop)
        signal.setitimer(signal.ITIMER_REAL, timeout)
    try:
        rc = main(argv)
    except SystemExit as e:
        rc = e.code
    except _Timeout:
        rc = "timeout"
    except BaseException:
        error = traceback.format_exc()
    finally:
        if timeout:
            signal.setitimer(signal.ITIMER_REAL, 0)
    err = capsys.readouterr().err
    after = _snapshot(root)
    left = sorted(set(after) - set(before))
    changed = sorted(p for p in before if after.get(p) != before[p])
    lines = [line for line in err.splitlines() if line.strip()]
    clear = len(lines) == 1 and "Traceback" not in err and all(s in lines[0] for s in fuzz.expect)
    _tally({"id": fuzz.id, "traceback": error is not None, "accepted": rc in (0, "timeout"),
            "left_output": rc not in (0, "timeout") and bool(left), "unclear": not clear, "rc": rc,
            "changed": bool(changed), "stderr": err[-300:], "error": (error or "")[-300:]})  # fmt: skip

    assert error is None, f"{argv} raised:\n{error}"
    assert rc == 2, f"{argv} exited {rc}; stderr: {err}"
    assert len(lines) == 1, f"expected one line on stderr, got:\n{err}"
    assert "Traceback" not in err
    for expected in fuzz.expect:
        assert expected in lines[0], f"{expected!r} not in {lines[0]!r}"
    assert not left, f"the failed run left {left}"
    assert not changed, f"the failed run changed {changed}"


# ----------------------------------------------------------------------------- what a failed run leaves


def _failing_training(monkeypatch, module: str) -> None:
    """Training that fails after the run folder was made (text cache and metrics written)."""
    import importlib

    def train(model, train_set, valid_set, cfg, **_: object) -> None:
        (Path(cfg.out_dir) / "metrics.jsonl").write_text("{}\n")
        raise ValueError("the loss diverged")

    monkeypatch.setattr(importlib.import_module(module), "train", train)


@pytest.mark.parametrize("command", ["train-tracks", "train-policy"])
def test_a_failed_training_run_removes_only_what_it_made(command, sources, tmp_path, monkeypatch, capsys):
    ws = Workspace(tmp_path, sources)
    _failing_training(monkeypatch, {"train-tracks": "anytraj.models.training_track_transformer",
                                    "train-policy": "anytraj.policies.factory"}[command])  # fmt: skip

    def argv(out: Path) -> list[str]:
        if command == "train-tracks":
            ws.tracks  # noqa: B018
            return [*train_tracks(ws, ws.tracks)[:3], str(out), *train_tracks(ws, ws.tracks)[4:]]
        return ["train-policy", str(ws.dataset), "--out", str(out), *TRAIN_POLICY]

    assert main(argv(tmp_path / "run")) == 2
    assert "the loss diverged" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()
    assert main(argv(tmp_path / "a" / "b" / "run")) == 2  # the parents it made go too
    assert not (tmp_path / "a").exists()
    run = tmp_path / "mine"  # a folder that was there keeps what it held
    (run / "notes").mkdir(parents=True)
    (run / "notes" / "n.txt").write_text("mine")
    assert main(argv(run)) == 2
    assert sorted(str(p.relative_to(run)) for p in run.rglob("*")) == ["notes", "notes/n.txt"]
