"""`anytraj cross-embodiment` end to end at the tiny scale (robosuite, two arms), and the dataset merge
and the videos ablation it is built from."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from anytraj.benchmark.cross_embodiment import ATTENTION_STAGES, CrossEmbodimentConfig, collect_configs
from anytraj.cli import main
from anytraj.data.compose import merge_datasets
from anytraj.data.format import Dataset, DatasetWriter, Episode
from anytraj.envs.collect import splits_for

pytestmark = pytest.mark.e2e  # end to end: `make test-fast` leaves these out


def _dataset(path, task: str, n: int, views=("agentview",), size: int = 8, collect_cfg=None) -> None:
    """`n` 3-frame episodes of `task`, the first labeled, the last held out; with `collect_cfg`, recorded as
    that collection made it (what planning reads of a collected dataset, without running the simulator)."""
    import dataclasses

    env_args = {"env_name": "robosuite"} | ({"collect": dataclasses.asdict(collect_cfg)} if collect_cfg else {})
    with DatasetWriter(path, env_args=env_args) as writer:
        names = []
        for i in range(n):
            obs = {f"{v}_rgb": np.full((3, size, size, 3), i, np.uint8) for v in views}
            obs["joint_states"] = np.full((3, 7), i, np.float32)
            names.append(writer.add(Episode(obs=obs, actions=np.zeros((3, 7), np.float32), instruction="lift",
                                            task=task, seed=i, success=True, has_actions=i == 0)))  # fmt: skip
        writer.set_mask("labeled", names[:1])
        writer.set_mask("valid", names[-1:])


def test_merge_keeps_every_episode_and_unites_the_splits(tmp_path):
    _dataset(tmp_path / "a.h5", "Lift-UR5e", 2)
    _dataset(tmp_path / "b.h5", "Lift-Panda", 3)
    summary = merge_datasets([tmp_path / "a.h5", tmp_path / "b.h5"], tmp_path / "ab.h5", progress=False)
    assert summary["episodes"] == 5 and summary["splits"] == {"labeled": 2, "valid": 2}
    with Dataset(tmp_path / "ab.h5") as ds:
        assert [ds.attrs(d)["task"] for d in ds.demo_names] == ["Lift-UR5e"] * 2 + ["Lift-Panda"] * 3
        assert ds.mask("labeled") == ["demo_0", "demo_2"] and ds.mask("valid") == ["demo_1", "demo_4"]
        assert int(ds.episode("demo_3").obs["agentview_rgb"][0, 0, 0, 0]) == 1  # b's second episode
        assert [p["path"] for p in ds.env_args["composed_from"]] == [str(tmp_path / "a.h5"), str(tmp_path / "b.h5")]
    _dataset(tmp_path / "c.h5", "Lift-IIWA", 1, views=("agentview", "eye_in_hand"))
    with pytest.raises(ValueError, match=r"c\.h5: \(simulator, views, frame sizes\)"):
        merge_datasets([tmp_path / "a.h5", tmp_path / "c.h5"], tmp_path / "ac.h5", progress=False)
    assert not (tmp_path / "ac.h5").exists()


def test_the_paper_sized_collection_has_160_source_videos_and_10_target_demos():
    source, target = collect_configs(CrossEmbodimentConfig())
    assert source.tasks == ["Lift-Panda"] and len(splits_for(source)["train"]) == 160
    assert not splits_for(source)["labeled"]
    assert target.tasks == ["Lift-UR5e"] and len(splits_for(target)["labeled"]) == 10
    assert len(splits_for(target)["valid"]) == 1 and target.valid_fraction == 0.1  # the committed dataset's
    for held_out in (2, 20, 37):  # enough held-out target episodes to diagnose: exactly that many, one video left
        _, more = collect_configs(CrossEmbodimentConfig(held_out_target=held_out))
        splits = splits_for(more)
        assert len(splits["valid"]) == held_out and len(splits["labeled"]) == 10
        assert len(splits["train"]) == 11 and not set(splits["valid"]) & set(splits["labeled"])
    with pytest.raises(ValueError, match="both Panda"):
        CrossEmbodimentConfig(target="Panda")
    # the different-embodiment videos: the Panda drawn as a lone gripper; the evaluated arm must be a real one
    assert collect_configs(CrossEmbodimentConfig(source="GripperOnly"))[0].tasks == ["Lift-GripperOnly"]
    with pytest.raises(ValueError, match="target arm 'GripperOnly'"):
        CrossEmbodimentConfig(source="Panda", target="GripperOnly")


@pytest.mark.e2e
def test_cross_embodiment_runs_end_to_end_and_each_track_transformer_sees_its_videos(tmp_path, capsys):
    out = tmp_path / "xemb"
    args = ["cross-embodiment", "--out", str(out), "--preset", "tiny", "--source-videos", "2", "--labeled", "2",
            "--seeds", "1", "--quiet"]  # fmt: skip
    assert main(args) == 0
    results = json.loads((out / "benchmark" / "results.json").read_text())
    assert sorted(results["methods"]) == ["atm", "atm_other_videos", "atm_own_videos", "bc"]
    assert results["config"]["tracker_params"] == {"geometry": "ray"}  # the exact tracks
    seen = {}
    for stage in ("track_transformer", "track_transformer_own_videos", "track_transformer_other_videos"):
        config = json.loads((out / "benchmark" / stage / "last" / "config.json").read_text())
        seen[stage] = config["dataset"]["tasks"]
    assert seen == {"track_transformer": ["Lift-Panda", "Lift-UR5e"], "track_transformer_own_videos": ["Lift-UR5e"],
                    "track_transformer_other_videos": ["Lift-Panda"]}  # fmt: skip
    evaluation = json.loads((out / "benchmark" / "evals" / "seed0" / "atm_other_videos.json").read_text())
    assert {e["task"] for e in evaluation["episodes"]} == {"Lift-UR5e"}  # evaluated on the target arm only
    assert "| Lift-UR5e |" in capsys.readouterr().out
    attention = (out / "benchmark" / "attention.md").read_text()
    for stage in ("track_transformer", "track_transformer_own_videos", "track_transformer_other_videos"):
        assert (
            f"![{stage}](attention_{stage}.png)" in attention
            and (out / "benchmark" / f"attention_{stage}.png").stat().st_size > 0
        )
        assert f"| {stage} | {ATTENTION_STAGES[stage]} | " in attention  # its focus measures, in the table
    focus = json.loads((out / "benchmark" / "attention_focus.json").read_text())
    assert set(focus) == set(ATTENTION_STAGES) and all(f["frames"] > 0 for f in focus.values())
    assert all(0 < f["mean"]["entropy"] <= 1 for f in focus.values())
    # ... and the report shows them: linked in report.md, embedded in the self-contained report.html
    figures = json.loads((out / "benchmark" / "results.json").read_text())["figures"]
    assert [f["path"] for f in figures] == [f"attention_{s}.png" for s in ATTENTION_STAGES]
    report = (out / "benchmark" / "report.md").read_text()
    assert "(<attention_track_transformer_own_videos.png>)" in report
    assert report.startswith("# Benchmark report: cross-embodiment, Lift: Panda videos, UR5e demonstrations")
    assert (out / "benchmark" / "report.html").read_text().count("data:image/png;base64,") == 1 + len(figures)
    # a second run is all cached
    assert main(args) == 0

    # The different-embodiment videos, with the first run as baselines: only atm trains; bc and atm_own_videos
    # are the first run's, shown with it.
    gripper = tmp_path / "gripper"
    assert (
        main([*args[:2], str(gripper), "--source", "GripperOnly", "--baselines", str(out / "benchmark"), *args[3:]])
        == 0
    )
    theirs = json.loads((out / "benchmark" / "results.json").read_text())
    ours = json.loads((gripper / "benchmark" / "results.json").read_text())
    assert list(ours["methods"]) == ["atm", "bc", "atm_own_videos"]
    assert ours["methods"]["bc"]["seeds"]["0"]["tasks"] == theirs["methods"]["bc"]["seeds"]["0"]["tasks"]
    videos = [v for m in ("bc", "atm_own_videos") for v in ours["methods"][m]["seeds"]["0"]["videos"]]
    assert videos and all((gripper / "benchmark" / v).is_file() for v in videos)  # linked where they are
    assert not (gripper / "benchmark" / "track_transformer_own_videos").exists()
    config = json.loads((gripper / "benchmark" / "track_transformer" / "last" / "config.json").read_text())
    assert config["dataset"]["tasks"] == ["Lift-GripperOnly", "Lift-UR5e"]
    assert [f["path"] for f in ours["figures"]] == [
        f"attention_{s}.png" for s in ("track_transformer", "track_transformer_own_videos")
    ]
    assert (gripper / "benchmark" / "attention_track_transformer_own_videos.png").read_bytes() == (
        out / "benchmark" / "attention_track_transformer_own_videos.png"
    ).read_bytes()
    report = (gripper / "benchmark" / "report.md").read_text()
    assert report.startswith("# Benchmark report: cross-embodiment, Lift: GripperOnly videos, UR5e demonstrations")
    assert "bc and atm_own_videos are the Panda experiment's" in report
    # Why reusing them is sound: the two merged datasets hold the same target episodes, splits and tracks.
    _assert_same_target_side(
        out / "data" / "Lift-UR5e+Panda-videos.h5", gripper / "data" / "Lift-UR5e+GripperOnly-videos.h5"
    )


def _assert_same_target_side(a: Path, b: Path) -> None:
    from anytraj.data.tracks_sidecar import TrackSidecar, sidecar_path

    with Dataset(a) as da, Dataset(b) as db:
        target = [d for d in da.demo_names if da.attrs(d)["task"] == "Lift-UR5e"]
        assert target and target == [d for d in db.demo_names if db.attrs(d)["task"] == "Lift-UR5e"]
        for split in ("labeled", "valid"):
            assert [d for d in da.mask(split) if d in target] == [d for d in db.mask(split) if d in target]
        for demo in target:
            ea, eb = da.episode(demo), db.episode(demo)
            assert np.array_equal(ea.actions, eb.actions) and ea.obs.keys() == eb.obs.keys()
            assert all(np.array_equal(ea.obs[k], eb.obs[k]) for k in ea.obs)
        views = da.views()
    with TrackSidecar(sidecar_path(a)) as ta, TrackSidecar(sidecar_path(b)) as tb:
        for demo in target:
            for view in views:
                assert all(
                    np.array_equal(x, y) for x, y in zip(ta.tracks(demo, view), tb.tracks(demo, view), strict=True)
                )


def test_baselines_must_be_this_experiment_with_another_source(tmp_path):
    from anytraj.benchmark.cross_embodiment import experiment_benchmark_config, load_baselines, with_baselines

    panda = CrossEmbodimentConfig()
    seeds = {str(s): {"tasks": {"Lift-UR5e": {"episodes": 20, "successes": 5}}, "videos": [f"entries/bc/seed{s}/v.mp4"]}
             for s in range(2)}  # fmt: skip
    theirs = {"name": "cross-embodiment, Lift: Panda videos, UR5e demonstrations", "experiment": dataclasses.asdict(panda),
              "config": json.loads(json.dumps(experiment_benchmark_config(panda, Path("m.h5")).to_dict())),
              "methods": {m: {"description": m, "seeds": seeds} for m in ("atm", "bc", "atm_own_videos")}}  # fmt: skip
    folder = tmp_path / "panda"
    folder.mkdir()

    def load(results: dict, **changes):
        (folder / "results.json").write_text(json.dumps(results))
        cfg = CrossEmbodimentConfig(source="GripperOnly", baselines=str(folder), **changes)
        return load_baselines(cfg, experiment_benchmark_config(cfg, Path("g.h5")))

    assert load(theirs) == theirs
    with pytest.raises(ValueError, match=r"labeled: 10 there, 5 here"):
        load(theirs, labeled=5)
    with pytest.raises(ValueError, match=r"eval_episodes: 20 there, 4 here"):
        load(theirs, benchmark={"eval_episodes": 4})
    with pytest.raises(ValueError, match=r"fewer than 2 finished seeds of \['atm_own_videos'\]"):
        load(theirs | {"methods": {**theirs["methods"], "atm_own_videos": {"seeds": {"0": seeds["0"]}}}})
    with pytest.raises(ValueError, match="not the results of a finished"):
        load({k: v for k, v in theirs.items() if k != "experiment"})
    with pytest.raises(FileNotFoundError, match=r"no results\.json"):
        load_baselines(CrossEmbodimentConfig(source="GripperOnly", baselines=str(tmp_path / "none")),
                       experiment_benchmark_config(panda, Path("g.h5")))  # fmt: skip
    assert experiment_benchmark_config(CrossEmbodimentConfig(baselines=str(folder)), Path("g.h5")).methods == ["atm"]

    ours = {"methods": {"atm": {"seeds": seeds}}, "notes": []}
    shown = with_baselines(ours, theirs, folder, tmp_path / "gripper" / "benchmark")
    assert list(shown["methods"]) == ["atm", "bc", "atm_own_videos"] and ours["methods"].keys() == {"atm"}
    assert shown["methods"]["bc"]["seeds"]["1"]["videos"] == ["../../panda/entries/bc/seed1/v.mp4"]
    assert "Panda experiment" in shown["methods"]["bc"]["description"] and len(shown["notes"]) == 1


RESULTS = Path(__file__).resolve().parents[1] / "docs" / "results"
# (results folder, its experiment): the robot-to-robot run, and the different-embodiment one on top of it
COMMITTED = {
    "cross_embodiment": CrossEmbodimentConfig(),
    "cross_embodiment_gripper": CrossEmbodimentConfig(
        source="GripperOnly", baselines=str(RESULTS / "cross_embodiment")
    ),
}


@pytest.mark.parametrize("folder", list(COMMITTED))
def test_the_committed_cross_embodiment_results_are_current_and_extendable(tmp_path, folder):
    """docs/results/<folder> holds entries and pre-training stages with the fingerprints today's code
    computes for its experiment, so `anytraj cross-embodiment --results docs/results/<folder>` on a new
    machine reuses them and runs only what is missing (it regenerates only the deterministic data); and the
    different-embodiment run's baselines pass the checks that let it show them."""
    from anytraj.benchmark.cross_embodiment import experiment_benchmark_config, load_baselines
    from anytraj.benchmark.pipeline import plan_benchmark
    from anytraj.benchmark.store import ResultsStore

    cfg, results = COMMITTED[folder], RESULTS / folder
    source_cfg, target_cfg = collect_configs(cfg)
    parts = [tmp_path / f"{c.tasks[0]}.h5" for c in (target_cfg, source_cfg)]
    for path, collect_cfg in zip(parts, (target_cfg, source_cfg), strict=True):
        _dataset(path, collect_cfg.tasks[0], 1, views=("agentview", "eye_in_hand"), collect_cfg=collect_cfg)
    merged = tmp_path / "merged.h5"
    merge_datasets(parts, merged, progress=False)
    store = ResultsStore(results)
    bench = experiment_benchmark_config(cfg, merged, results)
    if cfg.baselines:
        load_baselines(cfg, bench)
    plan = plan_benchmark(bench, tmp_path / "run", store, progress=False)

    stored = [kind for kind in plan.upstream if store.upstream_dir(kind).exists()]
    assert "track_transformer" in stored
    for kind in stored:
        assert store.upstream(kind, plan.upstream[kind].fp) is not None, kind
    assert store.upstream("track_eval", plan.evaluations["track_eval"].fp) is not None  # the held-out track error
    planned = {(m.name, seed): (evaluation, offline) for m, seed, _, evaluation, offline in plan.runs}
    entries = store.entries()
    assert entries, f"{results} holds no entry"
    for entry in entries:
        evaluation, offline = planned[(entry["method"], int(entry["seed"]))]
        assert entry["eval_fingerprint"] == evaluation.fp, (entry["method"], entry["seed"])
        assert entry["offline_fingerprint"] == offline.fp and entry["protocol_fingerprint"] == plan.protocol
