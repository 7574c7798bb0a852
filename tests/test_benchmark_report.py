"""The benchmark report: success math, the Markdown table, and the self-contained HTML."""

from __future__ import annotations

import base64
import copy
import re

import numpy as np
import pytest

from anytraj.benchmark.report import format_table, headline, success_chart_png, summarize, write_report
from anytraj.viz.tracks import write_video

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _seed(reach: int, push: int, videos: list[str] | None = None) -> dict:
    result = {"tasks": {"reach": {"episodes": 20, "successes": reach}, "push": {"episodes": 20, "successes": push}}}
    if videos is not None:
        result["videos"] = videos
    return result


@pytest.fixture
def results() -> dict:
    # Rates are exact binary fractions, so the means and stds can be compared with ==.
    return {
        "name": "mw2",
        "command": "anytraj benchmark --suite mw2 --seeds 2 --out runs/mw2",
        "date": "2026-12-12",
        "config": {"suite": "mw2", "seeds": 2},
        "versions": {"anytraj": "0.1.0", "python": "3.11.9"},
        "methods": {
            "atm": {
                "description": "ATM: track-guided policy",
                "seeds": {
                    "0": _seed(10, 5, ["seed0/atm/eval/videos/reach_ep00_success.mp4"]),  # 0.5, 0.25
                    "1": _seed(20, 10),  # 1.0, 0.5
                },
            },
            "bc": {"description": "BC baseline", "seeds": {"0": _seed(4, 0, []), "1": _seed(8, 4)}},
        },
        "track_prediction": {
            "reach": {"ade_px": 3.0, "fde_px": 5.0, "stay_ade_px": 4.0, "stay_fde_px": 8.0, "windows": 10},
            "all (agentview)": {"ade_px": 4.5, "fde_px": 7.0, "stay_ade_px": 6.0, "stay_fde_px": 10.0, "windows": 20},
            "all": {"ade_px": 4.6, "fde_px": 7.4, "stay_ade_px": 6.1, "stay_fde_px": 10.4, "windows": 40},
        },
        "stages": [
            {"name": "collect", "seconds": 590.2, "skipped": False},
            {"name": "seed0/atm/train", "seconds": 3725.0, "skipped": True},
        ],
        "notes": ["ATM helps most on push."],
    }


def test_summarize_math(results):
    atm = summarize(results)["atm"]
    # Seed rates: (0.5 + 0.25) / 2 = 0.375 and (1.0 + 0.5) / 2 = 0.75.
    assert atm["per_seed"] == {"0": 0.375, "1": 0.75}
    assert atm["mean"] == 0.5625 and atm["std"] == 0.1875 and atm["seeds"] == 2
    assert list(atm["tasks"]) == ["reach", "push"]
    assert atm["tasks"]["reach"] == {"mean": 0.75, "std": 0.25, "episodes": 40, "successes": 30}
    assert atm["tasks"]["push"] == {"mean": 0.375, "std": 0.125, "episodes": 40, "successes": 15}


def test_summarize_one_seed_has_zero_std(results):
    del results["methods"]["bc"]["seeds"]["1"]
    bc = summarize(results)["bc"]
    assert bc["seeds"] == 1 and bc["mean"] == 0.1 and bc["std"] == 0.0


@pytest.mark.parametrize("counts", [{"episodes": 0, "successes": 0}, {"episodes": 20, "successes": 21}])
def test_summarize_rejects_bad_counts(results, counts):
    results["methods"]["bc"]["seeds"]["1"]["tasks"]["push"] = counts
    with pytest.raises(ValueError, match=r"'bc' seed '1'"):
        summarize(results)


def test_format_table_percentages(results):
    table = format_table(results)
    assert "2 seeds" in table and "20 episodes per task per seed" in table
    lines = table.splitlines()
    assert lines[2] == "| task | atm | bc |"
    assert "| reach | 75 ± 25 % | 30 ± 10 % |" in lines
    assert "| **mean** | **56 ± 19 %** | **20 ± 10 %** |" in lines  # bc seeds: 0.1, 0.3


def test_format_table_one_seed_shows_no_spread(results):
    for method in ("atm", "bc"):
        del results["methods"][method]["seeds"]["1"]
    table = format_table(results)
    assert "| reach | 50 % | 20 % |" in table and "±" not in table.split("\n", 1)[1]


def test_chart_is_a_png(results):
    assert success_chart_png(results).startswith(PNG_MAGIC)


def test_write_report_files_and_markdown(results, tmp_path):
    md_path, html_path = write_report(results, tmp_path)
    assert (md_path, html_path) == (tmp_path / "report.md", tmp_path / "report.html")
    assert (tmp_path / "success.png").read_bytes().startswith(PNG_MAGIC)
    assert not list(tmp_path.glob(".*tmp*"))  # temp files renamed into place
    md = md_path.read_text()
    assert "`anytraj benchmark --suite mw2 --seeds 2 --out runs/mw2`" in md and "2026-12-12" in md
    assert "Mean success: atm 56 ± 19 %, bc 20 ± 10 % over 2 seeds." in md  # the methods of the results
    assert "![success](success.png)" in md
    # Aggregate track rows come before the tasks, "all" first.
    assert md.index("| all | 40 | 4.60 |") < md.index("| all (agentview) |") < md.index("| reach | 10 | 3.00 |")
    assert "[reach_ep00_success.mp4](<seed0/atm/eval/videos/reach_ep00_success.mp4>)" in md
    assert "- ATM helps most on push." in md
    assert "| collect | 9:50 |  |" in md and "| seed0/atm/train | 1:02:05 | cached |" in md
    assert "| **total** | **1:11:55** | **1 of 2 cached** |" in md
    assert '```json\n{\n  "suite": "mw2"' in md and "| torch |" not in md and "| anytraj | 0.1.0 |" in md


def test_html_is_self_contained_with_embedded_video(results, tmp_path):
    rel = results["methods"]["atm"]["seeds"]["0"]["videos"][0]
    video = write_video(np.full((4, 32, 32, 3), 120, dtype=np.uint8), tmp_path / rel)
    results["methods"]["bc"]["seeds"]["1"]["videos"] = ["seed1/bc/eval/videos/missing.mp4"]  # skipped
    _, html_path = write_report(results, tmp_path)
    page = html_path.read_text()
    png = re.search(r'src="data:image/png;base64,([A-Za-z0-9+/=]+)"', page)
    assert png and base64.b64decode(png.group(1)) == (tmp_path / "success.png").read_bytes()
    videos = re.findall(r'<video controls loop muted src="data:video/mp4;base64,([A-Za-z0-9+/=]+)"', page)
    assert [base64.b64decode(v) for v in videos] == [video.read_bytes()]
    assert "atm: reach_ep00_success.mp4" in page and "missing.mp4" not in page
    assert not re.search(r"""(src|href)\s*=\s*["']?\s*https?://""", page, re.IGNORECASE)
    assert "<script" not in page and "56 ± 19 %" in page and "1:02:05" in page


def test_max_videos_round_robin_over_methods(results, tmp_path):
    frames = np.zeros((4, 32, 32, 3), dtype=np.uint8)
    for method in ("atm", "bc"):
        paths = [f"seed0/{method}/eval/videos/v{i}.mp4" for i in range(3)]
        results["methods"][method]["seeds"]["0"]["videos"] = paths
    write_video(frames, tmp_path / "v.mp4")
    for method in ("atm", "bc"):
        for path in results["methods"][method]["seeds"]["0"]["videos"]:
            (tmp_path / path).parent.mkdir(parents=True, exist_ok=True)
            (tmp_path / path).write_bytes((tmp_path / "v.mp4").read_bytes())
    page = write_report(results, tmp_path, max_videos=3)[1].read_text()
    captions = re.findall(r"<figcaption>(.*?)</figcaption>", page)
    assert captions == ["atm: v0.mp4", "bc: v0.mp4", "atm: v1.mp4"]


def test_strings_are_escaped(results, tmp_path):
    evil = "<script>alert(1)</script>"
    for seed in results["methods"]["atm"]["seeds"].values():
        seed["tasks"][evil] = {"episodes": 2, "successes": 1}
    results["notes"] = [f"note {evil}"]
    results["methods"]["bc"]["description"] = evil
    page = write_report(results, tmp_path)[1].read_text()
    assert "<script" not in page
    assert "&lt;script&gt;alert(1)&lt;/script&gt;" in page and "note &lt;script&gt;" in page


def test_partial_run_without_track_prediction_renders(results, tmp_path):
    partial = copy.deepcopy(results)
    del partial["track_prediction"], partial["notes"], partial["stages"]
    del partial["methods"]["bc"]["seeds"]["1"]
    partial["methods"]["atm_track4"] = {"description": "ablation, not run yet", "seeds": {}}
    md_path, html_path = write_report(partial, tmp_path)
    md = md_path.read_text()
    assert "2 seeds (bc: 1)" in md and "Mean success: atm 56 ± 19 %, bc 10 % (seeds: atm 2, bc 1)." in md
    assert "| reach | 75 ± 25 % | 20 % |" in md
    assert "## Track prediction" not in md and "## Notes" not in md and "## Stage wall time" not in md
    assert "Track prediction" not in html_path.read_text()
    assert "atm_track4" not in summarize(partial)


def test_headline_says_what_the_table_shows(results):
    # atm 0.5625 vs bc 0.2 mean success; atm higher on both tasks; 40 episodes per task in all -> ±8 points
    line = headline(results)
    assert line.startswith(
        "What the table shows: atm +36 points vs bc (higher on 2, lower on 0, equal on 0 of 2 tasks)"
    )
    assert "2 seeds, 40 episodes per task and method in all" in line and "±8 points" in line
    assert "not measured" not in line
    for method in results["methods"].values():
        del method["seeds"]["1"]
    assert "the spread over training seeds is not measured" in headline(results)
    del results["methods"]["bc"]
    assert headline(results) is None


def test_held_out_action_error_counts_only_the_evaluated_tasks(results, tmp_path):
    """A dataset with another arm's videos holds their episodes out too; the report's error is the target's."""
    from anytraj.benchmark.report import offline_on_tasks

    tasks = {t for seeds in results["methods"].values() for seed in seeds["seeds"].values() for t in seed["tasks"]}
    own = {
        t: {"mse": 0.1 * (i + 1), "mse_static_tracks": 0.5, "frames": 10 * (i + 1)} for i, t in enumerate(sorted(tasks))
    }
    everything = {**own, "all": {"mse": 0.9, "mse_static_tracks": 0.9, "frames": 1000}}
    assert offline_on_tasks(everything, tasks) == everything["all"]  # every task evaluated: the stored mean
    other = {**own, "Lift-Panda": {"mse": 5.0, "mse_static_tracks": 5.0, "frames": 970}, "all": everything["all"]}
    frames = sum(r["frames"] for r in own.values())
    mean = sum(r["mse"] * r["frames"] for r in own.values()) / frames
    assert offline_on_tasks(other, tasks) == pytest.approx({"mse": mean, "mse_static_tracks": 0.5, "frames": frames})
    methods = list(results["methods"])
    with_offline = {**results, "offline_action_mse": {methods[0]: {"0": {"split": "valid", "errors": other}}}}
    write_report(with_offline, tmp_path)
    assert f"| {methods[0]} | 1 | {mean:.3f} | 0.500 |" in (tmp_path / "report.md").read_text()
