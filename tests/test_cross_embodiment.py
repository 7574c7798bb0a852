"""`anytraj cross-embodiment` end to end at the tiny scale (robosuite, two arms), and the dataset merge
and the videos ablation it is built from."""

from __future__ import annotations

import json

import numpy as np
import pytest

from anytraj.benchmark.cross_embodiment import ATTENTION_STAGES, CrossEmbodimentConfig, collect_configs
from anytraj.cli import main
from anytraj.data.compose import merge_datasets
from anytraj.data.format import Dataset, DatasetWriter, Episode
from anytraj.envs.collect import splits_for


def _dataset(path, task: str, n: int, views=("agentview",), size: int = 8) -> None:
    with DatasetWriter(path, env_args={"env_name": "robosuite"}) as writer:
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
    with pytest.raises(ValueError, match="both Panda"):
        CrossEmbodimentConfig(target="Panda")
    # the different-embodiment videos: the Panda drawn as a lone gripper; the evaluated arm must be a real one
    assert collect_configs(CrossEmbodimentConfig(source="GripperOnly"))[0].tasks == ["Lift-GripperOnly"]
    with pytest.raises(ValueError, match="target arm 'GripperOnly'"):
        CrossEmbodimentConfig(source="Panda", target="GripperOnly")


@pytest.mark.slow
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
    # ... and the report shows them: linked in report.md, embedded in the self-contained report.html
    figures = json.loads((out / "benchmark" / "results.json").read_text())["figures"]
    assert [f["path"] for f in figures] == [f"attention_{s}.png" for s in ATTENTION_STAGES]
    assert "(<attention_track_transformer_own_videos.png>)" in (out / "benchmark" / "report.md").read_text()
    assert (out / "benchmark" / "report.html").read_text().count("data:image/png;base64,") == 1 + len(figures)
    # a second run is all cached
    assert main(args) == 0
