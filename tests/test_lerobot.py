"""LeRobot v3.0 export and import: the layout, exact round trips, codec loss, bad folders, and an
imported action-free LeRobot dataset that is annotated and trained on."""

from __future__ import annotations

import itertools
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import imageio.v2 as imageio
import numpy as np
import pyarrow.parquet as pq
import pytest

from anytraj.cli import main
from anytraj.data.format import Dataset, DatasetFormatError, DatasetWriter, Episode
from anytraj.data.tracks_sidecar import TrackSidecar
from anytraj.interop.lerobot import VideoConfig, export_lerobot, import_lerobot

TINY_TT = {"dim": 32, "depth": 1, "heads": 2}


# -- helpers ------------------------------------------------------------------------------------


def write_synthetic(path, size=(33, 45), names=("demo_0", "demo_2", "demo_5")) -> str:
    """Three episodes with odd-sized smooth frames, a gap in the demo names, one without actions,
    states of different widths (robots), sim arrays and attrs, and splits whose order is not the demos'."""
    rng = np.random.default_rng(0)
    H, W = size
    with DatasetWriter(path, env_args={"env_name": "synthetic", "type": "synthetic", "fps": 12}) as writer:
        for i, name in enumerate(names):
            T = 5 + 2 * i

            def frames(T=T):
                noise = rng.uniform(0, 255, (T, H, W, 3)).astype(np.float32)
                return np.stack([cv2.GaussianBlur(f, (0, 0), 2.0) for f in noise]).astype(np.uint8)

            episode = Episode(
                obs={
                    "front_rgb": frames(),
                    "wrist_rgb": frames(),
                    "ee_pos": rng.normal(size=(T, 3)).astype(np.float32),
                    "gripper": rng.normal(size=(T, 1)).astype(np.float32),
                },
                actions=None if i == 1 else rng.uniform(-1, 1, (T, 2)).astype(np.float32),
                instruction=f"do thing {i % 2}",
                task=f"thing-{i % 2}",
                seed=100 + i,
                success=i != 2,
                has_actions=i != 1,
                states=rng.normal(size=(T, 4 + i)),
                states_spec="qpos|qvel",
                sim={"front/intrinsics": np.eye(3), "front/extrinsics": rng.normal(size=(T, 4, 4))},
                # a robot each: one scene (task, simulator, robot) has one state width
                sim_attrs={"simulator": "synthetic", "robot": f"arm{i}", "steps": 7},
            )
            writer.add(episode, name=name)
        writer.set_mask("train", ["demo_5", "demo_0"])
        writer.set_mask("valid", ["demo_2"])
        writer.set_mask("labeled", ["demo_0", "demo_5"])
        writer.set_mask("action_free", ["demo_2"])
    return str(path)


def assert_same_dataset(a_path, b_path) -> dict[str, np.ndarray]:
    """Everything but the frames equal (values and dtypes); returns the absolute frame errors per view."""
    errors: dict[str, list[np.ndarray]] = {}
    with Dataset(a_path) as a, Dataset(b_path) as b:
        assert a.demo_names == b.demo_names and a.env_args == b.env_args
        assert a.fingerprint() == b.fingerprint()
        assert a.splits() == b.splits()
        for split in a.splits():
            assert a.mask(split) == b.mask(split), split
        for name in a.demo_names:
            x, y = a.episode(name), b.episode(name)
            assert a.attrs(name) == b.attrs(name)
            assert sorted(x.obs) == sorted(y.obs)
            for key in x.obs:
                if key.endswith("_rgb"):
                    assert x.obs[key].shape == y.obs[key].shape, key
                    errors.setdefault(key, []).append(np.abs(x.obs[key].astype(int) - y.obs[key].astype(int)))
                else:
                    np.testing.assert_array_equal(x.obs[key], y.obs[key])
                    assert x.obs[key].dtype == y.obs[key].dtype
            if x.actions is None:
                assert y.actions is None
            else:
                np.testing.assert_array_equal(x.actions, y.actions)
            np.testing.assert_array_equal(x.states, y.states)
            assert x.states_spec == y.states_spec and sorted(x.sim) == sorted(y.sim)
            for key in x.sim:
                np.testing.assert_array_equal(x.sim[key], y.sim[key])
                assert x.sim[key].dtype == y.sim[key].dtype
            assert x.sim_attrs == y.sim_attrs
    return {k: np.concatenate([e.reshape(-1) for e in v]) for k, v in errors.items()}


def psnr(errors: np.ndarray) -> float:
    return float(10 * np.log10(255.0**2 / np.mean(errors.astype(np.float64) ** 2)))


def decoded_frames(path) -> int:
    reader = imageio.get_reader(path, format="FFMPEG")
    count = sum(1 for _ in reader)
    reader.close()
    return count


# -- the tiny Meta-World dataset with its sim tracks, exported and imported back ---------------


@pytest.fixture(scope="module")
def lerobot_tiny(tiny_dataset, tiny_tracks, tmp_path_factory):
    root = tmp_path_factory.mktemp("lerobot")
    export = export_lerobot(tiny_dataset, root / "tiny_lerobot", progress=False)
    back = import_lerobot(root / "tiny_lerobot", root / "back.h5", progress=False)
    return export, back


def test_round_trip_keeps_everything_exactly_and_frames_within_the_codec_loss(tiny_dataset, tiny_tracks, lerobot_tiny):
    export, back = lerobot_tiny
    assert export.track_views == ["agentview", "eye_in_hand"] and export.fps == 80  # Meta-World's control rate
    assert (back.episodes, back.labeled, back.action_free, back.skipped_features) == (4, 2, 2, [])
    errors = assert_same_dataset(tiny_dataset, back.out)
    # Measured with the default yuv420p crf 15 on these 64 px frames: mean 3.7 / 4.2 gray levels,
    # PSNR 31.2 / 27.2 dB (agentview / eye_in_hand); 4:2:0 chroma subsampling at saturated edges is most of it.
    for view, e in errors.items():
        assert e.mean() < 6.0 and psnr(e) > 25.0, (view, e.mean(), psnr(e))

    with Dataset(tiny_dataset) as a, Dataset(back.out) as b:
        original, imported = TrackSidecar(tiny_tracks, a), TrackSidecar(back.tracks, b)
        for key in ("tracker", "tracker_params", "sampling", "seed", "views", "source_fingerprint"):
            assert original.attrs[key] == imported.attrs[key], key
        for name in a.demo_names:
            for view in original.views:
                g, h = original.group(name, view), imported.group(name, view)
                assert sorted(g) == sorted(h) and dict(g.attrs) == dict(h.attrs)
                for key in g:
                    np.testing.assert_array_equal(g[key][()], h[key][()])
                    assert g[key].dtype == h[key].dtype
        TrackSidecar(tiny_tracks, b).close()  # same fingerprint: the original sidecar fits the imported dataset
        original.close()
        imported.close()


def test_the_folder_follows_lerobot_v3(lerobot_tiny):
    export, _ = lerobot_tiny
    root = export.out
    info = json.loads((root / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 80 and info["robot_type"] is None
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] == "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (4, 248, 2)
    assert (info["chunks_size"], info["data_files_size_in_mb"], info["video_files_size_in_mb"]) == (1000, 100, 500)
    assert info["splits"] == {"action_free": "1:2,3:4", "labeled": "0:1,2:3", "train": "0:4", "valid": ""}
    features = info["features"]
    assert features["observation.images.agentview"]["dtype"] == "video"
    assert features["observation.images.agentview"]["shape"] == [64, 64, 3]
    assert features["observation.state"]["shape"] == [50] and features["observation.state"]["names"][0] == "ee_pos.0"
    assert features["action"] == {"dtype": "float32", "shape": [4], "names": ["action.0", "action.1", "action.2", "action.3"]}  # fmt: skip
    assert features["observation.tracks.agentview"]["shape"] == [96]
    assert features["observation.tracks_vis.agentview"] == {"dtype": "bool", "shape": [48], "names": None}
    assert features["has_actions"]["dtype"] == "bool"

    data = pq.read_table(root / "data/chunk-000/file-000.parquet")
    assert data.num_rows == 248
    for column in ("observation.state", "action", "timestamp", "frame_index", "episode_index", "index", "task_index",
                   "has_actions", "observation.tracks.eye_in_hand", "observation.tracks_vis.eye_in_hand"):  # fmt: skip
        assert column in data.column_names
    assert data["index"].to_pylist() == list(range(248))

    episodes = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [e["episode_index"] for e in episodes] == [0, 1, 2, 3]
    assert episodes[0]["tasks"] == ["reach the goal position"] and episodes[0]["stats/action/count"] == [50]
    key = "videos/observation.images.agentview"
    assert episodes[0][f"{key}/from_timestamp"] == 0.0
    for prev, ep in itertools.pairwise(episodes):  # one file, episodes one after the other
        assert ep[f"{key}/file_index"] == 0 and ep[f"{key}/from_timestamp"] == prev[f"{key}/to_timestamp"]
        assert ep["dataset_from_index"] == prev["dataset_to_index"]
    assert episodes[-1][f"{key}/to_timestamp"] == pytest.approx(248 / 80)
    assert decoded_frames(root / "videos/observation.images.agentview/chunk-000/file-000.mp4") == 248

    tasks = pq.read_table(root / "meta/tasks.parquet")
    assert tasks["task_index"].to_pylist() == [0, 1]
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["__index_level_0__"]
    stats = json.loads((root / "meta/stats.json").read_text())
    assert set(stats["action"]) == {"min", "max", "mean", "std", "count"} and stats["action"]["count"] == [248]
    assert np.array(stats["observation.images.agentview"]["mean"]).shape == (3, 1, 1)


# What lerobot-doctor still warns of on an export of scripted Meta-World experts: the data itself,
# which an export must keep as it is (documented in docs/guide/lerobot.md).
INHERENT_WARNINGS = [
    r"zero variance \(constant value",  # padding of Meta-World's 39-D state, points always visible
    r"constant dimension\(s\) across ALL episodes",  # the same dimensions, per episode
    r"of values at (maximum|minimum)",  # the experts' gripper command saturates at +-1
    r"consecutive identical actions \(frozen\)|of action frozen",  # experts repeat an action while it holds
    r"shorter than (\d+ frames|chunk_size)|too short",  # experts succeed in 45-105 steps at 80 fps
    r"episode\(s\) flagged",  # the per-episode summary of the above
]


def test_lerobot_doctor_finds_no_failure_and_only_warnings_about_the_data_itself(lerobot_tiny):
    """LeRobot's dataset validator (lerobot-doctor 0.2.0, the dev extra) on the tiny export."""
    export, _ = lerobot_tiny
    doctor = Path(sys.executable).with_name("lerobot-doctor")
    done = subprocess.run([str(doctor), "check", str(export.out), "--json"], capture_output=True, text=True,
                          timeout=120, env={**os.environ, "HF_HUB_OFFLINE": "1"})  # fmt: skip
    report = json.loads(done.stdout)
    assert report["codebase_version"] == "v3.0" and report["total_frames"] == 248
    messages = [(c["name"], m["severity"], m["message"]) for c in report["checks"] for m in c["messages"]]
    assert not [m for m in messages if m[1] == "FAIL"], messages
    avoidable = [m for m in messages if m[1] == "WARN" and not any(re.search(p, m[2]) for p in INHERENT_WARNINGS)]
    assert not avoidable, avoidable
    # every constant dimension it finds is flagged in info.json, with std 0 (LeRobot's normaliser adds eps)
    info = json.loads((export.out / "meta/info.json").read_text())
    stats = json.loads((export.out / "meta/stats.json").read_text())
    constant = info["anytraj"]["constant_dims"]
    for _, _, message in messages:
        if found := re.match(r"(\S+)\[(\d+)\]: zero variance", message):
            key, dim = found[1], int(found[2])
            assert dim in constant[key] and stats[key]["std"][dim] == 0, message
    assert set(constant) >= {"observation.state", "sim_state"}
    data_columns = pq.read_schema(export.out / "data/chunk-000/file-000.parquet").names
    assert set(data_columns) <= set(stats), "every data column has its stats"


@pytest.mark.e2e
def test_gaps_nan_actions_ordered_splits_and_several_files_round_trip_near_losslessly(tmp_path):
    source = write_synthetic(tmp_path / "syn.h5")
    # Tiny file limits: every episode gets its own data and video file, two files per chunk.
    report = export_lerobot(source, tmp_path / "syn_lerobot", video=VideoConfig(crf=0, pix_fmt="yuv444p"),
                            chunks_size=2, data_files_size_in_mb=1e-4, video_files_size_in_mb=1e-4, progress=False)  # fmt: skip
    assert (report.data_files, report.video_files, report.fps) == (3, 6, 12)
    root = report.out
    assert (root / "data/chunk-001/file-000.parquet").exists()
    assert (root / "videos/observation.images.wrist/chunk-001/file-000.mp4").exists()
    info = json.loads((root / "meta/info.json").read_text())
    assert info["splits"] == {"action_free": "1:2", "labeled": "0:1,2:3", "train": "0:1,2:3", "valid": "1:2"}
    assert info["anytraj"]["splits"]["train"] == [2, 0]  # the exact order, which import restores
    assert info["features"]["sim_state"]["shape"] == [6]  # NaN-padded to the widest episode
    action = pq.read_table(root / "data/chunk-000/file-001.parquet")["action"].to_pylist()
    assert np.isnan(action).all()  # demo_2 recorded no actions

    back = import_lerobot(root, tmp_path / "back.h5", progress=False)
    assert back.tracks is None and (back.labeled, back.action_free) == (2, 1)
    errors = assert_same_dataset(source, back.out)
    for view, e in errors.items():  # yuv444p crf 0: measured max 2 gray levels
        assert e.max() <= 3, (view, e.max())


@pytest.mark.e2e
def test_cli_export_and_import_with_progress_and_overwrite(tmp_path, capsys):
    source = write_synthetic(tmp_path / "syn.h5")
    out = tmp_path / "syn_lerobot"
    assert main(["export-lerobot", source, "--out", str(out), "--robot-type", "sawyer"]) == 0
    captured = capsys.readouterr()
    assert "exported 3 episodes (21 frames at 12 fps, no tracks)" in captured.out
    assert "export-lerobot" in captured.err  # the per-episode progress bar
    assert json.loads((out / "meta/info.json").read_text())["robot_type"] == "sawyer"
    assert main(["export-lerobot", source, "--out", str(out), "--quiet"]) == 2
    assert "exists; pass --overwrite" in capsys.readouterr().err

    back = tmp_path / "back.h5"
    assert main(["import-lerobot", str(out), "--out", str(back)]) == 0
    captured = capsys.readouterr()
    assert "imported 3 episodes (21 frames; 2 labeled, 1 action-free" in captured.out
    assert "import-lerobot" in captured.err
    with Dataset(back) as ds:  # odd frame sizes survive yuv420p (padded on export, cropped on import)
        assert ds.episode("demo_5").obs["front_rgb"].shape == (9, 33, 45, 3)
    assert main(["import-lerobot", str(out), "--out", str(back), "--quiet"]) == 2
    assert main(["import-lerobot", str(out), "--out", str(back), "--quiet", "--overwrite"]) == 0


def strip_to_plain_lerobot(root) -> None:
    """What a LeRobot dataset of action-free videos looks like: no anytraj block or columns, no action."""
    info_path = root / "meta/info.json"
    info = json.loads(info_path.read_text())
    del info["anytraj"]
    for key in ("action", "has_actions", "sim_state"):
        del info["features"][key]
    info["splits"] = {"train": f"0:{info['total_episodes']}"}
    info_path.write_text(json.dumps(info, indent=4))
    for path in (root / "data").glob("*/*.parquet"):
        table = pq.read_table(path)
        pq.write_table(table.drop_columns(["action", "has_actions", "sim_state"]), path)
    path = root / "meta/episodes/chunk-000/file-000.parquet"
    table = pq.read_table(path)
    pq.write_table(table.drop_columns([c for c in table.column_names if c.startswith("anytraj/")]), path)


@pytest.mark.e2e
def test_an_imported_action_free_lerobot_dataset_is_annotated_and_trained_on(tiny_dataset, tiny_train_config, tmp_path):
    from anytraj.models.training_track_transformer import train_track_transformer
    from anytraj.tracking.annotate import AnnotateConfig, annotate
    from anytraj.tracking.sampling import SamplingConfig

    root = tmp_path / "plain"
    export_lerobot(tiny_dataset, root, with_tracks=False, progress=False)
    strip_to_plain_lerobot(root)
    report = import_lerobot(root, tmp_path / "plain.h5", progress=False)
    assert (report.labeled, report.action_free, report.tracks) == (0, 4, None)
    with Dataset(report.out) as ds:
        ep = ds.episode("demo_1")
        assert not ep.has_actions and ep.actions is None and ep.states is None
        assert ep.obs["state"].shape == (66, 50) and ep.instruction == "reach the goal position"
        assert ds.mask("train") == ds.demo_names and ds.env_args["env_name"] == "lerobot"

    sidecar = annotate(report.out, AnnotateConfig(tracker="lk", sampling=SamplingConfig(grid_size=4, num_points=16)),
                       progress=False)  # fmt: skip
    result = train_track_transformer(report.out, tiny_train_config(tmp_path / "tt", 3), model_overrides=TINY_TT,
                                     tracks=sidecar)  # fmt: skip
    assert result.step == 3 and (result.last_path / "model.safetensors").exists()


# -- bad or partial folders ----------------------------------------------------------------------


@pytest.fixture(scope="module")
def small_folder(tmp_path_factory):
    root = tmp_path_factory.mktemp("small")
    source = write_synthetic(root / "syn.h5")
    return export_lerobot(source, root / "syn_lerobot", progress=False).out


def _edit_info(root, edit) -> None:
    path = root / "meta/info.json"
    info = json.loads(path.read_text())
    edit(info)
    path.write_text(json.dumps(info))


def _drop_data_column(root, column) -> None:
    path = root / "data/chunk-000/file-000.parquet"
    pq.write_table(pq.read_table(path).drop_columns([column]), path)


BAD_FOLDERS = {
    "missing info.json": (lambda r: (r / "meta/info.json").unlink(), r"meta/info\.json: missing"),
    "wrong codebase_version": (
        lambda r: _edit_info(r, lambda i: i.update(codebase_version="v2.1")),
        r"meta/info\.json: codebase_version: expected 'v3\.0', found 'v2\.1'",
    ),
    "missing tasks.parquet": (lambda r: (r / "meta/tasks.parquet").unlink(), r"meta/tasks\.parquet: missing"),
    "missing parquet column": (
        lambda r: _drop_data_column(r, "observation.state"),
        r"data/chunk-000/file-000\.parquet: missing column\(s\) \['observation\.state'\]",
    ),
    "missing video file": (
        lambda r: (r / "videos/observation.images.front/chunk-000/file-000.mp4").unlink(),
        r"videos/observation\.images\.front/chunk-000/file-000\.mp4: missing: video of feature 'observation\.images\.front'",
    ),
    "action shape mismatch": (
        lambda r: _edit_info(r, lambda i: i["features"]["action"].update(shape=[3])),
        r"file-000\.parquet episode 0 column 'action': expected lists of 3 values \(the declared shape\), found 2",
    ),
    "state layout mismatch": (
        lambda r: _edit_info(r, lambda i: i["features"]["observation.state"].update(shape=[5])),
        r"meta/info\.json: anytraj\.state_layout: expected \[\[key, width\], \.\.\.\] summing to observation\.state's 5",
    ),
    "frame size mismatch": (
        lambda r: _edit_info(r, lambda i: i["features"]["observation.images.wrist"].update(shape=[64, 64, 3])),
        r"observation\.images\.wrist/chunk-000/file-000\.mp4: frames are 34x46, but meta/info\.json "
        r"features\.observation\.images\.wrist\.shape says 64x64",
    ),
    "missing episodes metadata": (
        lambda r: shutil.rmtree(r / "meta/episodes"),
        r"meta/episodes: missing",
    ),
}


@pytest.mark.parametrize("case", list(BAD_FOLDERS))
def test_bad_or_partial_folders_are_refused_before_anything_is_written(small_folder, tmp_path, case):
    corrupt, message = BAD_FOLDERS[case]
    root = tmp_path / "broken"
    shutil.copytree(small_folder, root)
    corrupt(root)
    out = tmp_path / "out.h5"
    with pytest.raises(DatasetFormatError, match=message):
        import_lerobot(root, out, progress=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["broken"]  # no output, no temporary file


def test_a_video_shorter_than_its_episodes_is_refused_and_nothing_is_left(small_folder, tmp_path, capsys):
    root = tmp_path / "short"
    shutil.copytree(small_folder, root)
    video = root / "videos/observation.images.front/chunk-000/file-000.mp4"
    first_episode = np.zeros((5, 34, 46, 3), dtype=np.uint8)  # the file held 3 episodes, 21 frames
    writer = imageio.get_writer(video, format="FFMPEG", fps=12, codec="libx264", macro_block_size=1)
    for frame in first_episode:
        writer.append_data(frame)
    writer.close()
    assert main(["import-lerobot", str(root), "--out", str(tmp_path / "out.h5"), "--quiet"]) == 2
    assert (
        "file-000.mp4: 0.42 s long (5 frames at 12 fps), but episode(s) up to 2 need 21 frames"
        in capsys.readouterr().err
    )
    assert sorted(p.name for p in tmp_path.iterdir()) == ["short"]


def test_export_with_another_datasets_tracks_is_refused_and_leaves_nothing(tiny_tracks, tmp_path):
    source = write_synthetic(tmp_path / "syn.h5")
    with pytest.raises(ValueError, match="source_fingerprint' does not match"):
        export_lerobot(source, tmp_path / "syn_lerobot", tracks=tiny_tracks, progress=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["syn.h5"]
