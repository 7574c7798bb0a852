"""`anytraj import-libero` on files written as LIBERO's `scripts/create_dataset.py` writes them, and the
one-line refusal when such a file is trained on directly."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from anytraj.cli import main
from anytraj.data.format import Dataset, DatasetFormatError, summarize
from anytraj.data.splits import action_free_training_demos, held_out_videos, split_demos
from anytraj.interop.libero import LiberoImportConfig, import_libero
from anytraj.policies.factory import labeled_demos

SIZE = 16  # frame side (LIBERO's are 128)


def frame_code(img: np.ndarray) -> int:
    """The index written into a frame by `write_libero_task` (its upright top-left pixel)."""
    return int(img[0, 0, 0])


def write_libero_task(path: Path, instruction: str | None, demos: int, T: int = 8, seed: int = 0) -> None:
    """A task file with the groups, keys, dtypes and attrs of LIBERO's create_dataset.py. Entry j of a demo
    encodes the step it belongs to: actions[j] = j and states[j] = j (before action j), the stored
    observation after action j encodes j + 1. Images are stored upside down ("opengl"): the code sits in
    the upright top-left pixel, i.e. the last stored row."""
    rng = np.random.default_rng(seed)
    with h5py.File(path, "w") as f:
        grp = f.create_group("data")
        grp.attrs["env_name"] = "Libero_Tabletop_Manipulation"
        if instruction is not None:
            grp.attrs["problem_info"] = json.dumps({"domain_name": "robosuite", "problem_name": "libero_tabletop_manipulation",
                                                    "language_instruction": instruction})  # fmt: skip
        grp.attrs["macros_image_convention"] = "opengl"
        grp.attrs["bddl_file_name"] = f"libero/bddl_files/libero_goal/{path.stem.removesuffix('_demo')}.bddl"
        grp.attrs["bddl_file_content"] = "(define (problem LIBERO_Tabletop_Manipulation))"
        grp.attrs["env_args"] = json.dumps({"type": 1, "env_name": "Libero_Tabletop_Manipulation",
                                            "problem_name": "libero_tabletop_manipulation", "env_kwargs": {}})  # fmt: skip
        total = 0
        for i in range(demos):
            ep = grp.create_group(f"demo_{i}")
            obs = ep.create_group("obs")
            steps = np.arange(T, dtype=np.float64)
            after = steps + 1  # the observation stored at j is the one after action j
            obs.create_dataset("gripper_states", data=np.stack([after, -after], axis=1))
            obs.create_dataset("joint_states", data=np.repeat(after[:, None], 7, axis=1))
            ee = rng.normal(size=(T, 6))
            obs.create_dataset("ee_states", data=ee)
            obs.create_dataset("ee_pos", data=ee[:, :3])
            obs.create_dataset("ee_ori", data=ee[:, 3:])
            images = rng.integers(0, 256, (T, SIZE, SIZE, 3), dtype=np.uint8)
            images[:, -1, 0, 0] = after.astype(np.uint8)  # opengl: the last stored row is the top one
            obs.create_dataset("agentview_rgb", data=images)
            obs.create_dataset("eye_in_hand_rgb", data=images[:, :, ::-1].copy())
            ep.create_dataset("actions", data=np.repeat(steps[:, None], 7, axis=1) + i / 100)
            ep.create_dataset("states", data=np.repeat(steps[:, None], 30, axis=1))
            ep.create_dataset("robot_states", data=np.repeat(after[:, None], 9, axis=1))
            dones = np.zeros(T, dtype=np.uint8)
            dones[-1] = 1
            ep.create_dataset("rewards", data=dones.copy())
            ep.create_dataset("dones", data=dones)
            ep.attrs["num_samples"] = T
            ep.attrs["model_file"] = f"<mujoco model='demo {i}'/>"
            ep.attrs["init_state"] = np.zeros(30)
            total += T
        grp.attrs["num_demos"] = demos
        grp.attrs["total"] = total


@pytest.fixture
def libero_dir(tmp_path) -> Path:
    root = tmp_path / "libero_goal"
    root.mkdir()
    write_libero_task(root / "open_the_middle_drawer_of_the_cabinet_demo.hdf5", "open the middle drawer of the cabinet",
                      demos=12)  # fmt: skip
    write_libero_task(root / "KITCHEN_SCENE3_turn_on_the_stove_demo.hdf5", None, demos=12, seed=1)
    return root


def test_import_flips_aligns_and_splits_as_documented(libero_dir, tmp_path):
    out = tmp_path / "goal.h5"
    summary = import_libero(
        libero_dir, out, LiberoImportConfig(labeled_per_task=10, valid_fraction=0.5), progress=False
    )
    assert summary["episodes"] == 24 and summary["frames"] == 24 * 7  # native alignment: T - 1 frames
    with Dataset(out) as ds:
        assert ds.native and sorted({ds.attrs(d)["task"] for d in ds}) == [
            "KITCHEN_SCENE3_turn_on_the_stove", "open_the_middle_drawer_of_the_cabinet"]  # fmt: skip
        ep = ds.episode("demo_0")  # files in name order: the KITCHEN_SCENE3 task first
        assert ep.instruction == "turn on the stove"  # from the file name: it has no problem_info
        assert ds.episode("demo_12").instruction == "open the middle drawer of the cabinet"
        # frame t: the observation from which action t was chosen, rendered at state t (all encode t)
        for t in range(ep.length):
            code = t + 1  # frame t = (obs stored at j = t, state and action stored at j = t + 1): all encode t + 1
            assert frame_code(ep.obs["agentview_rgb"][t]) == code == int(ep.states[t, 0]) == round(ep.actions[t, 0])
            assert ep.obs["joint_states"][t, 0] == code and ep.obs["robot_states"][t, 0] == code
        np.testing.assert_array_equal(ep.obs["eye_in_hand_rgb"][:, 0, -1, 0], np.arange(1, 8))  # flipped upright
        assert ep.obs["gripper_states"].dtype == np.float32 and ep.states.dtype == np.float64
        assert ds.attrs("demo_0")["has_actions"] and not ds.attrs("demo_10")["has_actions"]
        assert ds.episode("demo_10").actions is not None  # kept for analysis, as Meta-World's
        assert split_demos(ds, "labeled") == [f"demo_{i}" for i in (*range(10), *range(12, 22))]
        assert held_out_videos(ds) == ["demo_11", "demo_23"]  # the last of each task's action-free ones
        assert action_free_training_demos(ds) == ["demo_10", "demo_22"]
        assert len(labeled_demos(ds, 10)) == 20
        sim = ds.episode("demo_3")
        assert sim.sim_attrs["model_file"] == "<mujoco model='demo 3'/>" and sim.sim["init_state"].shape == (30,)
        assert ds.env_args["env_name"] == "libero" and ds.env_args["import"]["alignment"] == "native"


def test_as_stored_keeps_libero_pairs(libero_dir, tmp_path):
    out = tmp_path / "as_stored.h5"
    import_libero(libero_dir, out, LiberoImportConfig(alignment="as_stored"), progress=False)
    with Dataset(out) as ds:
        ep = ds.episode("demo_0")
        assert ep.length == 8
        assert frame_code(ep.obs["agentview_rgb"][0]) == 1 and ep.actions[0, 0] == 0.0  # obs after action 0


def test_a_libero_file_as_published_opens_but_training_says_to_import(libero_dir, tmp_path, capsys):
    path = next(libero_dir.glob("open_*"))
    with Dataset(path) as ds:
        assert ds.libero_as_published and ds.episode("demo_0").instruction == "open the middle drawer of the cabinet"
        for call in (lambda: split_demos(ds, "train"), lambda: labeled_demos(ds, 10)):
            with pytest.raises(ValueError, match=r"is a LIBERO file as published .*anytraj import-libero"):
                call()
    assert summarize(path)["libero_as_published"]
    code = main(["train-policy", str(path), "--bc", "--out", str(tmp_path / "tt"), "--max-steps", "1"])
    err = capsys.readouterr().err
    assert code == 2 and "import-libero" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "tt").exists()


def test_bad_files_are_refused_before_anything_is_written(libero_dir, tmp_path):
    out = tmp_path / "x.h5"
    broken = libero_dir / "broken_task_demo.hdf5"
    write_libero_task(broken, "do it", demos=10)
    with h5py.File(broken, "a") as f:
        del f["data/demo_4/obs/agentview_rgb"]
    with pytest.raises(DatasetFormatError, match=r"broken_task_demo.hdf5 demo_4: missing dataset 'obs/agentview_rgb'"):
        import_libero(libero_dir, out, progress=False)
    with h5py.File(broken, "a") as f:
        f["data/demo_4/obs/agentview_rgb"] = np.zeros((5, SIZE, SIZE, 3), dtype=np.uint8)
    with pytest.raises(DatasetFormatError, match=r"demo_4/obs/agentview_rgb: 5 entries, actions has 8"):
        import_libero(libero_dir, out, progress=False)
    with h5py.File(broken, "a") as f:
        del f["data/demo_4/obs/agentview_rgb"]
        f["data/demo_4/obs/agentview_rgb"] = np.zeros((8, SIZE, SIZE, 3), dtype=np.uint8)
        del f["data"].attrs["macros_image_convention"]
    with pytest.raises(DatasetFormatError, match=r"no attr 'macros_image_convention'.*--image-convention"):
        import_libero(libero_dir, out, progress=False)
    with pytest.raises(ValueError, match="3 task files, libero_goal has 10 tasks"):
        import_libero(libero_dir, out, LiberoImportConfig(suite="libero_goal", image_convention="opengl"),
                      progress=False)  # fmt: skip
    with pytest.raises(ValueError, match="fewer than labeled_per_task=11"):
        import_libero(libero_dir, out, LiberoImportConfig(labeled_per_task=11, image_convention="opengl"),
                      progress=False)  # fmt: skip
    assert not out.exists() and not list(tmp_path.glob("x.h5*"))


def test_the_cli_imports_and_refuses_to_overwrite(libero_dir, tmp_path, capsys):
    out = tmp_path / "goal.h5"
    assert main(["import-libero", str(libero_dir), "--out", str(out), "--quiet"]) == 0
    assert "24 episodes" in capsys.readouterr().out
    assert main(["import-libero", str(libero_dir), "--out", str(out), "--quiet"]) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert main(["import-libero", str(libero_dir), "--out", str(out), "--quiet", "--overwrite",
                 "--alignment", "as_stored"]) == 0  # fmt: skip
    with Dataset(out) as ds:
        assert ds.length("demo_0") == 8
