"""Tests of the native HDF5 dataset format: round trip, atomic writes, validation, summaries."""

from __future__ import annotations

import json
import re
from collections.abc import Callable
from pathlib import Path

import h5py
import numpy as np
import pytest

from anytraj import __version__
from anytraj.data.format import (
    FORMAT_VERSION,
    Dataset,
    DatasetFormatError,
    DatasetWriter,
    Episode,
    format_summary,
    summarize,
    validate_episode,
)

ENV_ARGS = {"suite": "metaworld", "cameras": ["corner2", "gripperPOV"], "image_size": 16}
# (task, T, has_actions): demo_1 is the one the broken-file tests damage.
EPISODES = [("reach", 10, True), ("push", 12, True), ("reach", 8, False)]
T1 = 12  # length of demo_1


def make_episode(rng: np.random.Generator, task: str, T: int, has_actions: bool) -> Episode:
    """A small but complete episode: 2 views at 16x16, proprio, actions, states, sim data."""
    sim = {"rand_vec": rng.normal(size=6)}
    for view in ("agentview", "eye_in_hand"):
        sim[f"{view}/intrinsics"] = np.array([[13.0, 0, 8], [0, 13.0, 8], [0, 0, 1]])
        sim[f"{view}/extrinsics"] = np.tile(np.eye(4), (T, 1, 1))  # (T, 4, 4)
    return Episode(
        obs={
            "agentview_rgb": rng.integers(0, 256, (T, 16, 16, 3), dtype=np.uint8),
            "eye_in_hand_rgb": rng.integers(0, 256, (T, 16, 16, 3), dtype=np.uint8),
            "ee_pos": rng.normal(size=(T, 3)).astype(np.float32),
            "gripper_states": rng.normal(size=(T, 1)).astype(np.float32),
        },
        actions=rng.uniform(-1, 1, (T, 4)).astype(np.float32),
        instruction=f"{task} the object",
        task=task,
        seed=int(rng.integers(1000)),
        success=True,
        has_actions=has_actions,
        states=rng.normal(size=(T, 8)),
        states_spec="qpos(5)+qvel(3)",
        sim=sim,
        sim_attrs={"model_xml": "<mujoco/>", "n_objects": 2, "fovy": 45.0},
    )


@pytest.fixture
def episodes() -> list[Episode]:
    rng = np.random.default_rng(0)
    return [make_episode(rng, task, T, labeled) for task, T, labeled in EPISODES]


@pytest.fixture
def good_file(tmp_path: Path, episodes: list[Episode]) -> Path:
    path = tmp_path / "mw.h5"
    with DatasetWriter(path, ENV_ARGS) as w:
        for ep in episodes:
            w.add(ep)
        w.set_mask("train", ["demo_0", "demo_1"])
        w.set_mask("valid", ["demo_2"])
    return path


def assert_episodes_equal(a: Episode, b: Episode) -> None:
    assert a.obs.keys() == b.obs.keys()
    for key in a.obs:
        assert a.obs[key].dtype == b.obs[key].dtype
        np.testing.assert_array_equal(a.obs[key], b.obs[key])
    np.testing.assert_array_equal(a.actions, b.actions)
    assert b.actions is None or b.actions.dtype == np.float32
    np.testing.assert_array_equal(a.states, b.states)
    assert (a.instruction, a.task, a.seed, a.success, a.has_actions, a.states_spec) == (
        b.instruction,
        b.task,
        b.seed,
        b.success,
        b.has_actions,
        b.states_spec,
    )
    assert a.sim.keys() == b.sim.keys()
    for key in a.sim:
        np.testing.assert_array_equal(a.sim[key], b.sim[key])
    assert a.sim_attrs == b.sim_attrs


# --- round trip ----------------------------------------------------------------------------


def test_round_trip(good_file: Path, episodes: list[Episode]) -> None:
    with Dataset(good_file) as ds:
        assert ds.format_version == FORMAT_VERSION
        assert ds.env_args == ENV_ARGS
        assert ds.demo_names == ["demo_0", "demo_1", "demo_2"]
        assert len(ds) == 3 and list(ds) == ds.demo_names
        assert "demo_1" in ds and "demo_3" not in ds
        assert ds.views() == ["agentview", "eye_in_hand"]
        assert ds.splits() == ["train", "valid"]
        assert ds.mask("train") == ["demo_0", "demo_1"]
        assert ds.mask("valid") == ["demo_2"]
        for name, ep in zip(ds, episodes, strict=True):
            got = ds.episode(name)
            assert_episodes_equal(ep, got)
            assert got.length == ep.length == ds.length(name)
            assert got.views == ["agentview", "eye_in_hand"]
            assert ds.attrs(name) == {
                "num_samples": ep.length,
                "instruction": ep.instruction,
                "task": ep.task,
                "success": ep.success,
                "seed": ep.seed,
                "has_actions": ep.has_actions,
            }

    with h5py.File(good_file, "r") as f:
        assert f["data"].attrs["total"] == sum(T for _, T, _ in EPISODES)
        assert f["data"].attrs["anytraj_version"] == __version__
        assert json.loads(f["data"].attrs["env_args"]) == ENV_ARGS
        rgb = f["data/demo_0/obs/agentview_rgb"]
        assert rgb.chunks == (1, 16, 16, 3) and rgb.compression == "gzip"
        assert f["mask/train"].dtype.kind == "S"  # bytes, as robomimic writes them


def test_episode_loads_only_requested_keys(good_file: Path) -> None:
    with Dataset(good_file) as ds:
        ep = ds.episode("demo_1", keys=["agentview_rgb", "ee_pos"])
        assert sorted(ep.obs) == ["agentview_rgb", "ee_pos"]
        assert ep.actions is not None and ep.actions.shape == (T1, 4)
        with pytest.raises(KeyError, match=r"demo_1.*depth"):
            ds.episode("demo_1", keys=["depth"])
        with pytest.raises(KeyError, match="demo_9"):
            ds.episode("demo_9")


def test_action_free_episode_without_actions(tmp_path: Path, episodes: list[Episode]) -> None:
    path = tmp_path / "videos.h5"
    no_actions = episodes[0]
    no_actions.actions, no_actions.has_actions = None, False
    empty = episodes[1]
    empty.actions, empty.has_actions = np.zeros((0,), np.float32), False
    with DatasetWriter(path, {}) as w:
        w.add(no_actions)
        w.add(empty)
    with Dataset(path) as ds:
        for name in ds:
            ep = ds.episode(name)
            assert ep.actions is None and not ep.has_actions
        summary = summarize(path)
    assert summary["action_dim"] is None and summary["action_free"] == 2
    assert "no labeled episodes" in format_summary(summary)


def test_demo_names_sort_numerically(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    path = tmp_path / "many.h5"
    with DatasetWriter(path, {}, compression=None) as w:
        names = [w.add(make_episode(rng, "reach", 2, True)) for _ in range(11)]
        names.append(w.add(make_episode(rng, "reach", 2, True), name="demo_12"))
        names.append(w.add(make_episode(rng, "reach", 2, True)))  # demo_12 is taken
    expected = [f"demo_{i}" for i in [*range(11), 12, 13]]
    assert names == expected
    with Dataset(path) as ds:
        assert ds.demo_names == expected  # demo_10 after demo_9, not after demo_1


def test_writer_rejects_misuse(tmp_path: Path, episodes: list[Episode]) -> None:
    with DatasetWriter(tmp_path / "x.h5", {}) as w:
        w.add(episodes[0])
        with pytest.raises(ValueError, match="already added"):
            w.add(episodes[1], name="demo_0")
        with pytest.raises(ValueError, match="demo_<int>"):
            w.add(episodes[1], name="episode_1")
        with pytest.raises(DatasetFormatError, match=r"mask/train.*demo_4"):
            w.set_mask("train", ["demo_0", "demo_4"])
    with pytest.raises(ValueError, match="closed"):
        w.add(episodes[1])
    with pytest.raises(TypeError):
        DatasetWriter(tmp_path / "y.h5", {"bad": object()})


# --- atomic writes -------------------------------------------------------------------------


def test_exception_leaves_existing_file_untouched(good_file: Path, episodes: list[Episode]):
    before = good_file.read_bytes()
    with pytest.raises(RuntimeError, match="boom"), DatasetWriter(good_file, {}) as w:
        w.add(episodes[0])
        raise RuntimeError("boom")
    assert good_file.read_bytes() == before
    assert [p.name for p in good_file.parent.iterdir()] == [good_file.name]


def test_bad_episode_is_rejected_before_writing(tmp_path: Path, episodes: list[Episode]):
    path = tmp_path / "new.h5"
    bad = episodes[1]
    bad.obs["agentview_rgb"] = bad.obs["agentview_rgb"].astype(np.float32)
    with pytest.raises(DatasetFormatError) as err, DatasetWriter(path, {}) as w:
        w.add(episodes[0])
        w.add(bad)
    assert str(path) in str(err.value)
    assert "demo_1: obs/agentview_rgb: expected dtype uint8, found float32" in str(err.value)
    assert list(tmp_path.iterdir()) == []  # neither the file nor its temp file


# --- validation ----------------------------------------------------------------------------


def test_validate_episode(episodes: list[Episode]) -> None:
    ep = episodes[0]
    validate_episode(ep, "mem demo_0")
    ep.obs["ee_pos"] = ep.obs["ee_pos"][:-1]
    with pytest.raises(DatasetFormatError, match=re.escape("as obs/agentview_rgb), found 9")):
        validate_episode(ep, "mem demo_0")

    ep = episodes[1]
    ep.actions = None
    with pytest.raises(DatasetFormatError, match="mem demo_1: actions: has_actions is True"):
        validate_episode(ep, "mem demo_1")

    ep = episodes[2]
    ep.obs["gripper_states"][4, 0] = np.inf
    with pytest.raises(DatasetFormatError, match=r"obs/gripper_states: .*first at frame 4"):
        validate_episode(ep, "mem demo_2")
    ep.obs = {"ee_pos": ep.obs["ee_pos"]}
    with pytest.raises(DatasetFormatError, match="at least one '<view>_rgb' key"):
        validate_episode(ep, "mem demo_2")


def _rewrite(f: h5py.File, key: str, data: np.ndarray) -> None:
    """Replace a dataset, keeping its attrs."""
    attrs = dict(f[key].attrs)
    del f[key]
    f[key] = data
    f[key].attrs.update(attrs)


def _empty_demo_1(f: h5py.File) -> None:
    demo = f["data/demo_1"]
    for ds in [*demo.values(), *demo["obs"].values()]:
        if isinstance(ds, h5py.Dataset):
            _rewrite(f, ds.name, ds[:0])
    for view in ("agentview", "eye_in_hand"):
        _rewrite(f, f"{demo.name}/sim/{view}/extrinsics", np.zeros((0, 4, 4)))
    demo.attrs["num_samples"] = 0
    f["data"].attrs["total"] = f["data"].attrs["total"] - T1


D1 = "data/demo_1"
D1_OBS = f"{D1}/obs"

# (break the file, what the message must say after the file name)
BREAKERS: dict[str, tuple[Callable[[h5py.File], None], str]] = {
    "no obs group": (lambda f: f.__delitem__(D1_OBS), "demo_1: missing group 'obs'"),
    "no rgb view": (
        lambda f: [f.__delitem__(f"{D1_OBS}/{v}_rgb") for v in ("agentview", "eye_in_hand")],
        "demo_1: obs: expected at least one '<view>_rgb' key, found ['ee_pos', 'gripper_states']",
    ),
    "no num_samples": (
        lambda f: f[D1].attrs.__delitem__("num_samples"),
        "demo_1: missing attr 'num_samples'",
    ),
    "no instruction": (
        lambda f: f[D1].attrs.__delitem__("instruction"),
        "demo_1: missing attr 'instruction'",
    ),
    "rgb float": (
        lambda f: _rewrite(f, f"{D1_OBS}/agentview_rgb", f[f"{D1_OBS}/agentview_rgb"][()] / 255),
        "demo_1: obs/agentview_rgb: expected dtype uint8, found float64",
    ),
    "actions float64": (
        lambda f: _rewrite(f, f"{D1}/actions", f[f"{D1}/actions"][()].astype(np.float64)),
        "demo_1: actions: expected dtype float32, found float64",
    ),
    "states float32": (
        lambda f: _rewrite(f, f"{D1}/states", f[f"{D1}/states"][()].astype(np.float32)),
        "demo_1: states: expected dtype float64, found float32",
    ),
    "proprio float64": (
        lambda f: _rewrite(f, f"{D1_OBS}/ee_pos", f[f"{D1_OBS}/ee_pos"][()].astype(np.float64)),
        "demo_1: obs/ee_pos: expected dtype float32, found float64",
    ),
    "rgb 3-D": (
        lambda f: _rewrite(f, f"{D1_OBS}/agentview_rgb", f[f"{D1_OBS}/agentview_rgb"][..., 0]),
        f"demo_1: obs/agentview_rgb: expected shape (T, H, W, 3), found ({T1}, 16, 16)",
    ),
    "rgba": (
        lambda f: _rewrite(f, f"{D1_OBS}/eye_in_hand_rgb", np.zeros((T1, 16, 16, 4), dtype=np.uint8)),
        f"demo_1: obs/eye_in_hand_rgb: expected shape (T, H, W, 3), found ({T1}, 16, 16, 4)",
    ),
    "actions 1-D": (
        lambda f: _rewrite(f, f"{D1}/actions", f[f"{D1}/actions"][:, 0]),
        f"demo_1: actions: expected shape (T, A), found ({T1},)",
    ),
    "proprio short": (
        lambda f: _rewrite(f, f"{D1_OBS}/ee_pos", f[f"{D1_OBS}/ee_pos"][:-1]),
        f"demo_1: obs/ee_pos: length mismatch: expected {T1} frames (num_samples), found {T1 - 1}",
    ),
    "actions short": (
        lambda f: _rewrite(f, f"{D1}/actions", f[f"{D1}/actions"][:-2]),
        f"demo_1: actions: length mismatch: expected {T1} frames (num_samples), found {T1 - 2}",
    ),
    "states short": (
        lambda f: _rewrite(f, f"{D1}/states", f[f"{D1}/states"][1:]),
        f"demo_1: states: length mismatch: expected {T1} frames (num_samples), found {T1 - 1}",
    ),
    "num_samples wrong": (
        lambda f: f[D1].attrs.__setitem__("num_samples", T1 + 1),
        f"demo_1: obs/agentview_rgb: length mismatch: expected {T1 + 1} frames (num_samples), found {T1}",
    ),
    "extrinsics short": (
        lambda f: _rewrite(f, f"{D1}/sim/agentview/extrinsics", np.zeros((3, 4, 4))),
        f"demo_1: sim/agentview/extrinsics: length mismatch: expected {T1} frames",
    ),
    "nan actions": (
        lambda f: f[f"{D1}/actions"].__setitem__((3, 1), np.nan),
        "demo_1: actions: expected finite values, found NaN/inf (first at frame 3)",
    ),
    "inf states": (
        lambda f: f[f"{D1}/states"].__setitem__((5, 0), np.inf),
        "demo_1: states: expected finite values, found NaN/inf (first at frame 5)",
    ),
    "nan proprio": (
        lambda f: f[f"{D1_OBS}/gripper_states"].__setitem__((0, 0), np.nan),
        "demo_1: obs/gripper_states: expected finite values, found NaN/inf (first at frame 0)",
    ),
    "empty episode": (_empty_demo_1, "demo_1: empty episode: expected at least 1 frame, found 0"),
    "unknown format": (
        lambda f: f["data"].attrs.__setitem__("anytraj_format", 99),
        "data: unknown anytraj_format 99, expected one of [1]",
    ),
    "labeled without actions": (
        lambda f: f.__delitem__(f"{D1}/actions"),
        "demo_1: actions: has_actions is True but actions are missing or empty",
    ),
    "labeled with empty actions": (
        lambda f: _rewrite(f, f"{D1}/actions", np.zeros((0,), np.float32)),
        "demo_1: actions: has_actions is True but actions are missing or empty",
    ),
    "action dims differ": (
        lambda f: _rewrite(f, f"{D1}/actions", np.zeros((T1, 7), np.float32)),
        "demo_1: actions: expected 4 dims (as demo_0), found 7",
    ),
    "mask names unknown demo": (
        lambda f: _rewrite(f, "mask/valid", np.array([b"demo_2", b"demo_7"])),
        "mask/valid: names demos that do not exist: ['demo_7']",
    ),
    "total wrong": (
        lambda f: f["data"].attrs.__setitem__("total", 1),
        "data: attr 'total' is 1, but num_samples sum to 30",
    ),
    "env_args not JSON": (
        lambda f: f["data"].attrs.__setitem__("env_args", "{suite: metaworld"),
        "data: attr 'env_args' is not JSON",
    ),
    "no data group": (lambda f: f.__delitem__("data"), "missing group 'data'"),
}


@pytest.mark.parametrize("case", list(BREAKERS))
def test_broken_file_is_rejected_on_open(good_file: Path, case: str) -> None:
    breaker, expected = BREAKERS[case]
    with h5py.File(good_file, "a") as f:
        breaker(f)
    with pytest.raises(DatasetFormatError, match=re.escape(expected)) as err:
        Dataset(good_file)
    assert str(err.value).startswith(str(good_file))


def test_validate_false_skips_checks(good_file: Path) -> None:
    with h5py.File(good_file, "a") as f:
        f[f"{D1}/actions"][0, 0] = np.nan
    with Dataset(good_file, validate=False) as ds:
        assert np.isnan(ds.episode("demo_1").actions[0, 0])


def test_not_an_hdf5_file(tmp_path: Path) -> None:
    path = tmp_path / "notes.h5"
    path.write_text("not hdf5")
    with pytest.raises(DatasetFormatError, match="not a readable HDF5 file"):
        Dataset(path)
    with pytest.raises(FileNotFoundError):
        Dataset(tmp_path / "missing.h5")


# --- external robomimic / LIBERO files -----------------------------------------------------


def write_libero_style(path: Path, env_args: dict, problem_info: dict | None) -> None:
    """A file laid out as LIBERO publishes them: float64 arrays, no anytraj attrs."""
    rng = np.random.default_rng(2)
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_args"] = json.dumps(env_args)
        if problem_info is not None:
            data.attrs["problem_info"] = json.dumps(problem_info)
        data.attrs["total"] = 11
        for i, T in enumerate([5, 6]):
            demo = data.create_group(f"demo_{i}")
            demo.attrs["num_samples"] = T
            demo.attrs["model_file"] = "<mujoco/>"
            if i == 0:  # the second demo is an action-free video
                demo["actions"] = rng.uniform(-1, 1, (T, 7))
            demo["obs/agentview_rgb"] = rng.integers(0, 256, (T, 8, 8, 3), dtype=np.uint8)
            demo["obs/eye_in_hand_rgb"] = rng.integers(0, 256, (T, 8, 8, 3), dtype=np.uint8)
            demo["obs/joint_states"] = rng.normal(size=(T, 7))
            demo["obs/gripper_states"] = rng.normal(size=(T, 2))
            demo["states"] = rng.normal(size=(T, 20))
            demo["dones"] = np.zeros(T, dtype=np.uint8)
            demo["rewards"] = np.zeros(T, dtype=np.uint8)
        f["mask/train"] = np.array([b"demo_0", b"demo_1"])


def test_libero_style_file_opens(tmp_path: Path) -> None:
    path = tmp_path / "libero.hdf5"
    info = {"problem_name": "libero_tabletop", "language_instruction": "put the bowl on the plate"}
    write_libero_style(path, {"env_name": "Libero_Tabletop"}, info)
    with Dataset(path) as ds:
        assert ds.format_version is None
        assert ds.env_args == {"env_name": "Libero_Tabletop"}
        assert ds.demo_names == ["demo_0", "demo_1"]
        assert ds.mask("train") == ["demo_0", "demo_1"]
        labeled, video = ds.episode("demo_0"), ds.episode("demo_1")
        assert labeled.instruction == video.instruction == "put the bowl on the plate"
        assert (labeled.task, labeled.success, labeled.seed) == ("", True, -1)
        assert labeled.has_actions and labeled.actions.dtype == np.float32
        assert labeled.actions.shape == (5, 7)
        assert not video.has_actions and video.actions is None
        assert labeled.obs["joint_states"].dtype == np.float32
        assert labeled.states.dtype == np.float64
        assert ds.attrs("demo_0")["model_file"] == "<mujoco/>"
    summary = summarize(path)
    assert summary["format_version"] is None
    assert summary["tasks"] == {"": {"episodes": 2, "labeled": 1, "action_free": 1, "success": 2, "mean_length": 5.5}}
    assert summary["libero_as_published"]
    assert "LIBERO as published (to train on it: anytraj import-libero)" in format_summary(summary)


def test_external_instruction_fallbacks(tmp_path: Path) -> None:
    in_env_args = tmp_path / "a.hdf5"
    write_libero_style(in_env_args, {"problem_info": {"language_instruction": "open it"}}, None)
    as_words = tmp_path / "b.hdf5"
    write_libero_style(as_words, {}, {"language_instruction": ["close", "the", "drawer"]})
    nothing = tmp_path / "KITCHEN_SCENE3_turn_on_the_stove_demo.hdf5"  # as the reference code: the file name
    write_libero_style(nothing, {}, None)
    for path, expected in [(in_env_args, "open it"), (as_words, "close the drawer"), (nothing, "turn on the stove")]:
        with Dataset(path) as ds:
            assert ds.episode("demo_1").instruction == expected


def test_external_file_is_still_validated(tmp_path: Path) -> None:
    path = tmp_path / "libero.hdf5"
    write_libero_style(path, {}, None)
    with h5py.File(path, "a") as f:
        f["data/demo_0/actions"][2, 6] = np.nan
    with pytest.raises(DatasetFormatError, match=re.escape("demo_0: actions: expected finite")):
        Dataset(path)
    with h5py.File(path, "a") as f:
        _rewrite(f, "data/demo_0/actions", np.zeros((5, 7), dtype=np.int64))
    with pytest.raises(DatasetFormatError, match="demo_0: actions: expected a float dtype"):
        Dataset(path)


# --- summary -------------------------------------------------------------------------------


def test_summarize(good_file: Path, episodes: list[Episode]) -> None:
    s = summarize(good_file)
    assert s["path"] == str(good_file)
    assert s["format_version"] == FORMAT_VERSION and s["env_args"] == ENV_ARGS
    assert (s["episodes"], s["frames"], s["labeled"], s["action_free"]) == (3, 30, 2, 1)
    assert s["tasks"] == {
        "push": {"episodes": 1, "labeled": 1, "action_free": 0, "success": 1, "mean_length": 12.0},
        "reach": {"episodes": 2, "labeled": 1, "action_free": 1, "success": 2, "mean_length": 9.0},
    }
    assert s["views"] == {"agentview": (16, 16), "eye_in_hand": (16, 16)}
    assert s["proprio"] == {"ee_pos": 3, "gripper_states": 1}
    assert s["length"] == {"min": 8, "mean": 10.0, "max": 12}
    assert s["splits"] == {"train": 2, "valid": 1}
    # Action range over the labeled episodes only (demo_2 has actions, but not for training).
    labeled = np.concatenate([episodes[0].actions, episodes[1].actions])
    assert s["action_dim"] == 4
    np.testing.assert_allclose(s["action_min"], labeled.min(axis=0))
    np.testing.assert_allclose(s["action_max"], labeled.max(axis=0))

    text = format_summary(s)
    assert f"format    anytraj {FORMAT_VERSION}" in text
    assert "episodes  3 (2 labeled, 1 action-free), 30 frames" in text
    assert "length    min 8 / mean 10.0 / max 12" in text
    assert "views     agentview 16x16, eye_in_hand 16x16" in text
    assert "proprio   ee_pos 3, gripper_states 1" in text
    assert "splits    train 2, valid 1" in text
    assert re.search(r"^task\s+episodes\s+labeled\s+action-free\s+success\s+mean length$", text, re.M)
    assert re.search(r"^push\s+1\s+1\s+0\s+1\s+12\.0$", text, re.M)
    assert re.search(r"^reach\s+2\s+1\s+1\s+2\s+9\.0$", text, re.M)
