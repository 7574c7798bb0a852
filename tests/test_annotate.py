"""Annotation into the sidecar: shapes, untouched source, resume after a kill; video import."""

from __future__ import annotations

import hashlib
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from anytraj.data.format import Dataset
from anytraj.data.tracks_sidecar import TrackSidecar
from anytraj.data.video_import import import_videos
from anytraj.tracking.annotate import AnnotateConfig, annotate
from anytraj.tracking.sampling import SamplingConfig
from anytraj.viz.tracks import write_video

SMALL_SAMPLING = SamplingConfig(grid_size=8, num_points=48)


def _sha(path: str | Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def annotated(tiny_dataset, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("tracks") / "tiny.tracks.h5"
    before = _sha(tiny_dataset)
    annotate(tiny_dataset, AnnotateConfig(tracker="sim", sampling=SMALL_SAMPLING), out=out, progress=False)
    assert _sha(tiny_dataset) == before, "annotate must leave the source dataset byte-identical"
    return out


def test_sidecar_holds_tracks_for_every_episode_and_view(tiny_dataset, annotated):
    with Dataset(tiny_dataset) as ds, TrackSidecar(annotated, ds) as sidecar:
        assert sidecar.tracker == "sim" and sidecar.views == ["agentview", "eye_in_hand"]
        assert json.loads(sidecar.attrs["sampling"])["num_points"] == 48
        assert "depth_abs_tol" in json.loads(sidecar.attrs["tracker_params"])
        for demo in ds.demo_names:
            for view in sidecar.views:
                tracks, vis = sidecar.tracks(demo, view)
                assert tracks.shape == (ds.length(demo), 48, 2) and tracks.dtype == np.float32
                assert vis.shape == (ds.length(demo), 48) and vis.dtype == bool
                group = sidecar.group(demo, view)
                t = int(group.attrs["query_frame"])
                # At its query frame every point is where it was asked for, and visible.
                np.testing.assert_allclose(tracks[t], group["queries"][()][:, 1:], atol=1e-5)
                assert vis[t].all()


def test_resampled_points_mostly_move(tiny_dataset, annotated):
    """The variance filter steers points onto moving parts: most resampled agentview points move."""
    with TrackSidecar(annotated) as sidecar:
        tracks, _ = sidecar.tracks("demo_0", "agentview")
    motion = np.linalg.norm(tracks - tracks[:1], axis=-1).max(axis=0) * 64  # px
    assert (motion > 1.0).mean() > 0.5


def test_existing_sidecar_needs_overwrite(tiny_dataset, annotated):
    with pytest.raises(FileExistsError, match="--overwrite"):
        annotate(tiny_dataset, AnnotateConfig(sampling=SMALL_SAMPLING), out=annotated, progress=False)


def test_killed_annotate_resumes_to_the_same_tracks(tiny_dataset, annotated, tmp_path):
    out = tmp_path / "resumed.tracks.h5"
    args = [sys.executable, "-m", "anytraj.cli", "annotate", tiny_dataset, "--tracker", "sim", "--grid-size", "8",
            "--num-points", "48", "--out", str(out), "--quiet"]  # fmt: skip
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    parts = Path(str(out) + ".parts")
    deadline = time.time() + 120
    while time.time() < deadline and len(list(parts.glob("demo_*.h5"))) < 1:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not out.exists() and len(list(parts.glob("demo_*.h5"))) >= 1
    annotate(tiny_dataset, AnnotateConfig(tracker="sim", sampling=SMALL_SAMPLING), out=out, progress=False)
    with h5py.File(annotated, "r") as a, h5py.File(out, "r") as b:
        for demo in a["data"]:
            for view in a["data"][demo]:
                for key in ("tracks", "vis", "queries"):
                    np.testing.assert_array_equal(
                        a[f"data/{demo}/{view}/{key}"][()], b[f"data/{demo}/{view}/{key}"][()]
                    )


def test_imported_videos_annotate_with_lk_and_refuse_sim(tiny_dataset, tmp_path):
    folder = tmp_path / "videos"
    folder.mkdir()
    with Dataset(tiny_dataset) as ds:
        for i, demo in enumerate(ds.demo_names[:2]):
            write_video(ds.episode(demo).obs["agentview_rgb"], folder / f"clip_{i}.mp4", fps=10)
    (folder / "clip_0.json").write_text(json.dumps({"instruction": "reach the goal", "task": "reach"}))
    (folder / "clip_1.txt").write_text("press the button\n")
    out = tmp_path / "videos.h5"
    assert import_videos(folder, out, image_size=64, progress=False) == 2
    with Dataset(out) as ds:
        ep = ds.episode("demo_1")
        assert ep.instruction == "press the button" and ep.task == "clip" and not ep.has_actions
        assert ep.obs["agentview_rgb"].shape[1:] == (64, 64, 3)
    with pytest.raises(ValueError, match="simulator state"):
        annotate(out, AnnotateConfig(tracker="sim", sampling=SMALL_SAMPLING), progress=False)
    sidecar = annotate(out, AnnotateConfig(tracker="lk", sampling=SMALL_SAMPLING), progress=False)
    with Dataset(out) as ds, TrackSidecar(sidecar, ds) as tracks:
        assert tracks.tracker == "lk" and tracks.tracks("demo_0", "agentview")[0].shape[1] == 48


def test_video_without_instruction_is_rejected_before_writing(tmp_path):
    folder = tmp_path / "videos"
    folder.mkdir()
    write_video(np.zeros((3, 32, 32, 3), dtype=np.uint8), folder / "a.mp4")
    with pytest.raises(ValueError, match=r"a\.json or a\.txt"):
        import_videos(folder, tmp_path / "out.h5", progress=False)
    (folder / "a.json").write_text('{"task": "x"}')
    with pytest.raises(ValueError, match="instruction"):
        import_videos(folder, tmp_path / "out.h5", progress=False)
    assert not (tmp_path / "out.h5").exists()


def _fail_on(monkeypatch, demo: str, error: BaseException) -> None:
    """Make tracking `demo` fail with `error` (after its part's temporary file was created)."""
    import anytraj.tracking.annotate as module
    from anytraj.tracking.sampling import sample_and_track as real

    def sample_and_track(tracker, video, context, *args):
        if f" {demo} " in context.source:
            raise error
        return real(tracker, video, context, *args)

    monkeypatch.setattr(module, "sample_and_track", sample_and_track)


LK_CFG = AnnotateConfig(tracker="lk", sampling=SamplingConfig(grid_size=4, num_points=8))


def test_a_failed_annotate_removes_the_parts_folder_it_made(tiny_dataset, tmp_path, monkeypatch):
    out = tmp_path / "t.tracks.h5"
    _fail_on(monkeypatch, "demo_2", ValueError("bad episode"))
    with pytest.raises(ValueError, match="bad episode"):
        annotate(tiny_dataset, LK_CFG, out=out, progress=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_a_failed_annotate_keeps_an_earlier_runs_parts_and_removes_only_its_own_temporaries(
    tiny_dataset, tmp_path, monkeypatch
):
    out = tmp_path / "t.tracks.h5"
    parts = Path(f"{out}.parts")
    parts.mkdir()  # as an earlier, interrupted run left it
    _fail_on(monkeypatch, "demo_2", ValueError("bad episode"))
    with pytest.raises(ValueError, match="bad episode"):
        annotate(tiny_dataset, LK_CFG, out=out, progress=False)
    assert sorted(p.name for p in parts.iterdir()) == ["config.json", "demo_0.h5", "demo_1.h5"]
    stale = parts / ".demo_3.h5.tmp-999999999-0badc0de"  # what an earlier run left: not this run's to remove
    stale.write_bytes(b"")
    _fail_on(monkeypatch, "demo_3", ValueError("bad episode"))
    with pytest.raises(ValueError, match="bad episode"):
        annotate(tiny_dataset, LK_CFG, out=out, progress=False)
    assert sorted(p.name for p in parts.iterdir()) == sorted(
        ["config.json", "demo_0.h5", "demo_1.h5", "demo_2.h5", stale.name]
    )
    monkeypatch.undo()
    annotate(tiny_dataset, LK_CFG, out=out, progress=False)  # resumes, and finishes
    assert out.is_file() and not parts.exists()
