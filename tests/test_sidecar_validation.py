"""The track sidecar is validated against its dataset like the dataset itself; what stays accepted.

The refusals of malformed files, one per kind, are in tests/test_fuzz.py (through the CLI); here
the API: what a valid or legacy file gives, which checks run when, and the dataset-side checks
that must not refuse the files the project and LIBERO write.
"""

from __future__ import annotations

import re
import shutil
from pathlib import Path
from types import SimpleNamespace

import h5py
import numpy as np
import pytest

from anytraj.data.format import Dataset, DatasetFormatError, DatasetKeyError
from anytraj.data.tracks_sidecar import (
    FINGERPRINT_ATTR,
    SidecarFormatError,
    SidecarKeyError,
    TrackSidecar,
    sidecar_path,
)


@pytest.fixture
def copies(tiny_dataset, tiny_tracks, tmp_path) -> tuple[Path, Path]:
    dataset = Path(shutil.copy(tiny_dataset, tmp_path / "tiny.h5"))
    return dataset, Path(shutil.copy(tiny_tracks, sidecar_path(dataset)))


def test_annotate_records_the_source_fingerprint(tiny_dataset, tiny_tracks):
    with Dataset(tiny_dataset) as ds, TrackSidecar(tiny_tracks, ds) as sidecar:
        assert sidecar.fingerprint == ds.fingerprint() == sidecar.attrs[FINGERPRINT_ATTR]
        assert re.fullmatch(r"[0-9a-f]{64}", sidecar.fingerprint)
        assert sidecar.demo_names == ds.demo_names and sidecar.views == ds.views()
        sidecar.check_values()
        grid, kept, queries, query_frame = sidecar.sampling("demo_0", "agentview")
        assert grid.shape == (64, 3) and kept.shape == (64,) and queries.shape == (48, 3)
        assert 0 <= query_frame < ds.length("demo_0")


def test_the_fingerprint_depends_on_names_lengths_and_env_args_only(copies):
    dataset, _ = copies
    with Dataset(dataset) as ds:
        before = ds.fingerprint()
    with h5py.File(dataset, "a") as f:  # content outside names/lengths/env_args: same fingerprint
        f["data/demo_1"].attrs["instruction"] = "another instruction"
    with Dataset(dataset) as ds:
        assert ds.fingerprint() == before
    with h5py.File(dataset, "a") as f:
        f["data"].attrs["env_args"] = f["data"].attrs["env_args"].replace('"seed": 0', '"seed": 1')
    with Dataset(dataset) as ds:
        assert ds.fingerprint() != before


def test_a_sidecar_written_before_fingerprints_is_accepted_with_the_other_checks(copies):
    dataset, tracks = copies
    with h5py.File(tracks, "a") as f:
        del f.attrs[FINGERPRINT_ATTR]
    with Dataset(dataset) as ds, TrackSidecar(tracks, ds) as sidecar:
        assert sidecar.fingerprint is None
        assert sidecar.tracks("demo_3", "eye_in_hand")[0].shape == (ds.length("demo_3"), 48, 2)
    with h5py.File(tracks, "a") as f:  # ... and still checked against the dataset's lengths
        del f["data/demo_3/eye_in_hand/vis"]
        f["data/demo_3/eye_in_hand/vis"] = np.ones((5, 48), bool)
    with (
        Dataset(dataset) as ds,
        pytest.raises(SidecarFormatError, match=r"demo_3 view eye_in_hand: vis: expected shape"),
    ):
        TrackSidecar(tracks, ds)


def test_the_sidecar_of_another_dataset_is_refused(copies, tmp_path):
    dataset, tracks = copies
    other = Path(shutil.copy(dataset, tmp_path / "other.h5"))
    with h5py.File(other, "a") as f:
        f["data"].attrs["env_args"] = f["data"].attrs["env_args"].replace('"seed": 0', '"seed": 3')
    with Dataset(other) as ds, pytest.raises(SidecarFormatError) as err:
        TrackSidecar(tracks, ds)
    message = str(err.value)
    assert message.startswith(str(tracks)) and FINGERPRINT_ATTR in message and "another dataset" in message


def test_values_are_checked_when_read_and_by_check_values(copies):
    dataset, tracks = copies
    with h5py.File(tracks, "a") as f:
        f["data/demo_2/agentview/tracks"][4, 1, 1] = np.nan
        f["data/demo_3/eye_in_hand/vis"][...] = False
    with Dataset(dataset) as ds, TrackSidecar(tracks, ds) as sidecar:  # structure fine: opens
        sidecar.tracks("demo_0", "agentview")
        with pytest.raises(SidecarFormatError, match=r"demo_2 view agentview: tracks: .*frame 4, point 1"):
            sidecar.tracks("demo_2", "agentview")
        with pytest.raises(SidecarFormatError, match=r"demo_3 view eye_in_hand: vis: no point is visible"):
            sidecar.check_values(["demo_3"], ["eye_in_hand"])
        with pytest.raises(SidecarFormatError, match="demo_2 view agentview"):
            sidecar.check_values()


def test_unknown_episodes_and_views_are_key_errors_reported_as_bad_input(copies):
    dataset, tracks = copies
    with Dataset(dataset) as ds, TrackSidecar(tracks, ds) as sidecar:
        with pytest.raises(SidecarKeyError, match="topview") as err:
            sidecar.tracks("demo_0", "topview")
        assert isinstance(err.value, KeyError) and isinstance(err.value, ValueError)
        assert str(err.value).startswith(str(tracks))  # no KeyError quotes around the message
        with pytest.raises(DatasetKeyError, match=r"no obs key 'topview_rgb'"):
            ds.episode("demo_0", keys=["topview_rgb"])


def test_an_unreadable_sidecar_is_a_format_error_naming_it(copies):
    dataset, tracks = copies
    tracks.write_bytes(tracks.read_bytes()[:1000])
    with Dataset(dataset) as ds, pytest.raises(SidecarFormatError, match=re.escape(f"{tracks}: not a readable")):
        TrackSidecar(tracks, ds)
    tracks.unlink()
    with pytest.raises(FileNotFoundError, match="anytraj annotate"):
        TrackSidecar(tracks)


def test_a_sidecar_claiming_unwritten_tracks_is_refused_before_reading(copies):
    dataset, tracks = copies
    with h5py.File(tracks, "a") as f:
        g = f["data/demo_1/agentview"]
        T = g["tracks"].shape[0]
        del g["tracks"]
        g.create_dataset("tracks", shape=(T, 48, 2), dtype=np.float32, chunks=(1, 48, 2))  # never written
    with Dataset(dataset) as ds, pytest.raises(SidecarFormatError, match=r"demo_1 view agentview: tracks: shape"):
        TrackSidecar(tracks, ds)


def test_eval_tracks_refuses_an_all_invisible_sidecar_instead_of_scoring_zero(copies):
    from anytraj.models.evaluation_track_transformer import evaluate_track_model

    dataset, tracks = copies
    with h5py.File(tracks, "a") as f:
        for demo in f["data"].values():
            for view in demo.values():
                view["vis"][...] = False
    model = SimpleNamespace(eval=lambda: None, config=SimpleNamespace(horizon=16))  # never asked to predict
    text = {"reach the goal position": np.zeros(4, np.float32)}
    with pytest.raises(SidecarFormatError, match="vis: no point is visible"):
        evaluate_track_model(model, dataset, ["demo_0"], text, ["agentview"], tracks=tracks, progress=False)


# --- the dataset side: typed attrs, same keys, disjoint splits, stored data ---------------------


def test_the_project_and_external_files_still_open(tiny_dataset, tmp_path):
    with Dataset(tiny_dataset) as ds:
        assert len(ds) == 4 and all(isinstance(ds.attrs(d)["has_actions"], bool) for d in ds)
    path = tmp_path / "robomimic.hdf5"  # robomimic's prefixed splits, disjoint
    with h5py.File(path, "w") as f:
        for i in range(4):
            f[f"data/demo_{i}/obs/agentview_rgb"] = np.zeros((3, 8, 8, 3), np.uint8)
            f[f"data/demo_{i}/actions"] = np.zeros((3, 7))
            f[f"data/demo_{i}"].attrs["num_samples"] = 3
        for split, names in {
            "train": [0, 1, 2],
            "valid": [3],
            "20_percent_train": [0],
            "20_percent_valid": [1],
        }.items():
            f[f"mask/{split}"] = np.array([f"demo_{i}".encode() for i in names])
    with Dataset(path) as ds:
        assert ds.mask("20_percent_valid") == ["demo_1"]
    with h5py.File(path, "a") as f:
        del f["mask/20_percent_valid"]
        f["mask/20_percent_valid"] = np.array([b"demo_0"])
    with pytest.raises(DatasetFormatError, match=r"mask/20_percent_valid: shares demos with mask/20_percent_train"):
        Dataset(path)


def test_has_actions_must_be_a_bool_not_a_string(copies):
    dataset, _ = copies
    with h5py.File(dataset, "a") as f:
        f["data/demo_1"].attrs["has_actions"] = "False"
    with pytest.raises(DatasetFormatError, match=r"demo_1: attr 'has_actions': expected a bool, found str 'False'"):
        Dataset(dataset)


def test_one_episode_without_a_camera_is_refused_not_dropped(copies):
    dataset, _ = copies
    with h5py.File(dataset, "a") as f:
        del f["data/demo_2/obs/agentview_rgb"]
    with pytest.raises(DatasetFormatError, match=r"demo_2: obs keys differ from demo_0's.*'obs/agentview_rgb'"):
        Dataset(dataset)
