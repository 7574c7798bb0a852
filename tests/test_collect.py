"""Expert collection: validated output, successful experts, worker-count independence, resume."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import h5py
import numpy as np
import pytest

from anytraj.data.format import Dataset
from anytraj.envs import env_name_of, make
from anytraj.envs.collect import CollectConfig, collect, episode_seed, splits_for


def _assert_same_h5(path_a: str | Path, path_b: str | Path) -> None:
    """Every dataset and attribute of two files is equal."""
    with h5py.File(path_a, "r") as a, h5py.File(path_b, "r") as b:
        names_a, names_b = [], []
        a.visit(names_a.append)
        b.visit(names_b.append)
        assert names_a == names_b
        for name in ["/", *names_a]:
            assert dict(a[name].attrs) == dict(b[name].attrs) or _attrs_equal(a[name].attrs, b[name].attrs), name
            if isinstance(a[name], h5py.Dataset):
                np.testing.assert_array_equal(a[name][()], b[name][()], err_msg=name)


def _attrs_equal(x, y) -> bool:
    return x.keys() == y.keys() and all(np.array_equal(x[k], y[k]) for k in x)


def test_tiny_collect_validates_and_experts_succeeded(tiny_dataset, tiny_config):
    with Dataset(tiny_dataset) as ds:
        assert len(ds) == 4
        # The env's own env_args (what rebuilds it), then what collect adds.
        assert list(ds.env_args) == ["env_name", "type", "env_kwargs", "tasks", "collect"]
        assert ds.env_args["env_name"] == ds.env_args["type"] == "metaworld"
        assert ds.env_args["env_kwargs"] == {
            "image_size": 64,
            "views": {"agentview": "corner2", "eye_in_hand": "gripperPOV"},
            "max_steps": 500,
        }
        assert ds.env_args["collect"]["env_name"] == "metaworld"
        assert ds.views() == ["agentview", "eye_in_hand"]
        for name in ds.demo_names:
            attrs = ds.attrs(name)
            ep = ds.episode(name)
            assert attrs["success"] and ep.success
            assert attrs["has_actions"] == (attrs["episode_index"] < tiny_config.labeled_per_task)
            T = ep.length
            assert ep.states.shape[0] == T and ep.states.dtype == np.float64
            assert ep.actions.shape == (T, 4)
            assert ep.sim["agentview/extrinsics"].shape == (T, 4, 4)
            assert ep.sim["agentview/intrinsics"].shape == (3, 3)
            # Stops a few steps after the first success.
            assert ep.sim_attrs["success_step"] + tiny_config.steps_after_success + 1 == T
        assert set(ds.mask("labeled")) | set(ds.mask("action_free")) == set(ds.demo_names)


def test_stored_actions_replay_to_the_stored_frames_and_succeed(tiny_dataset):
    with Dataset(tiny_dataset) as ds:
        ep = ds.episode(ds.demo_names[0])
        env_args = ds.env_args
    env = make(env_name_of(env_args), ep.task, **env_args["env_kwargs"])
    obs, _ = env.reset(seed=ep.seed)
    success = False
    for t in range(ep.length):
        np.testing.assert_array_equal(obs["agentview_rgb"], ep.obs["agentview_rgb"][t], err_msg=f"frame {t}")
        obs, _, _, _, info = env.step(ep.actions[t])
        success |= info["success"]
    assert success


def test_output_is_identical_whatever_the_worker_count(tiny_dataset, tiny_config, tmp_path):
    other = tmp_path / "two_workers.h5"
    collect(other, tiny_config, workers=2, progress=False)
    _assert_same_h5(tiny_dataset, other)


def test_splits_label_the_first_episodes_and_hold_out_validation():
    cfg = CollectConfig(tasks=["reach", "push"], episodes_per_task=12, labeled_per_task=2, valid_fraction=0.1)
    splits = splits_for(cfg)
    assert [e for t, e in splits["labeled"] if t == "reach"] == [0, 1]
    assert [e for t, e in splits["valid"] if t == "reach"] == [11]
    assert not set(splits["valid"]) & set(splits["labeled"])
    assert len(splits["train"]) + len(splits["valid"]) == 24


def test_episode_seeds_are_distinct_across_tasks_episodes_attempts_and_streams():
    seeds = {
        episode_seed(0, t, e, a, s) for t in ["reach", "push"] for e in range(20) for a in range(3) for s in (0, 1)
    }
    assert len(seeds) == 2 * 20 * 3 * 2


def test_bad_collect_options_are_rejected():
    with pytest.raises(ValueError, match="labeled_per_task"):
        CollectConfig(tasks=["reach"], episodes_per_task=2, labeled_per_task=3)
    with pytest.raises(ValueError, match="episodes_per_task"):
        CollectConfig(tasks=["reach"], episodes_per_task=0)
    with pytest.raises(ValueError, match=r"unknown env 'gazebo'.*metaworld"):
        CollectConfig(tasks=["reach"], env_name="gazebo")


def test_existing_output_is_not_overwritten_without_consent(tiny_dataset, tiny_config):
    before = Path(tiny_dataset).read_bytes()
    with pytest.raises(FileExistsError, match="--overwrite"):
        collect(tiny_dataset, tiny_config, progress=False)
    assert Path(tiny_dataset).read_bytes() == before


@pytest.mark.e2e
def test_killed_collect_resumes_and_matches_an_uninterrupted_run(tmp_path, tiny_config):
    cfg = replace(tiny_config, tasks=["reach"], episodes_per_task=4)
    reference = tmp_path / "reference.h5"
    collect(reference, cfg, workers=1, progress=False)

    out = tmp_path / "resumed.h5"
    args = [sys.executable, "-m", "anytraj.cli", "collect", "--tasks", "reach", "--episodes-per-task", "4",
            "--labeled-per-task", "1", "--image-size", "64", "--out", str(out), "--quiet"]  # fmt: skip
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    parts = tmp_path / "resumed.h5.parts"
    deadline = time.time() + 120
    while time.time() < deadline and len(list(parts.glob("*.h5"))) < 2:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not out.exists(), "the run was killed before it could finish"
    done_before = len(list(parts.glob("*.h5")))
    assert 2 <= done_before < 4

    # A different configuration must not silently mix with the interrupted parts.
    with pytest.raises(ValueError, match="another configuration"):
        collect(out, replace(cfg, seed=1), progress=False)

    report = collect(out, cfg, progress=False)
    assert report.resumed_units == done_before
    assert not parts.exists()
    _assert_same_h5(reference, out)


def test_an_expert_that_cannot_finish_is_a_one_line_error_and_writes_no_dataset(tmp_path, capsys):
    """Three steps are too few for any Meta-World expert: every attempt fails, and the CLI says
    which task, how many attempts and what to change, with no traceback and no dataset."""
    from anytraj.cli import main

    out = tmp_path / "data.h5"
    argv = ["collect", "--tasks", "reach", "--episodes-per-task", "1", "--labeled-per-task", "1",
            "--image-size", "32", "--max-steps", "3", "--quiet", "--out", str(out)]  # fmt: skip
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("anytraj collect: error: metaworld task 'reach', episode 0: the scripted expert failed 20")
    assert "within 3 steps" in err and "--max-steps" in err and "Traceback" not in err
    assert not out.exists()
