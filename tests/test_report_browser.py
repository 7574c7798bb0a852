"""The benchmark's report.html as a browser shows it: headless Chromium opens the file, runs without a
console error, shows the success table and the chart, and decodes and plays every embedded video.

Chromium is Debian's `chromium`, installed by `make install` (scripts/install_system_deps.sh); it is
driven over the DevTools protocol by scripts/screenshot_report.py, with nothing downloaded.
"""

from __future__ import annotations

import base64
import importlib.util
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from anytraj.benchmark.report import write_report
from anytraj.viz.tracks import write_video

ROOT = Path(__file__).resolve().parents[1]
COMMITTED_REPORT = ROOT / "docs" / "results" / "mw10" / "report.html"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"

_spec = importlib.util.spec_from_file_location("screenshot_report", ROOT / "scripts" / "screenshot_report.py")
browser = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(browser)

pytestmark = [
    pytest.mark.e2e,
    pytest.mark.skipif(
        browser.find_chromium() is None,
        reason="chromium is not installed, so report.html cannot be opened in a browser: `make install` "
        "(scripts/install_system_deps.sh) installs Debian's chromium",
    ),
]

# Known colours, one per video, different in every channel: a decoded frame must show them (a swapped
# channel order or a wrong colour range would not).
COLORS = {"atm": (200, 120, 40), "bc": (40, 120, 200)}
SIZES = {"atm": (128, 256), "bc": (65, 97)}  # (H, W); odd sizes are padded by one pixel to even ones


def _video(color: tuple[int, int, int], height: int, width: int, frames: int = 20) -> np.ndarray:
    """(T, H, W, 3): a plain background with a white square moving along the bottom edge."""
    video = np.empty((frames, height, width, 3), dtype=np.uint8)
    video[:] = color
    side = height // 4
    for t in range(frames):
        x = t * (width - side) // (frames - 1)
        video[t, height - side :, x : x + side] = 255
    return video


def _results() -> dict:
    def seed(reach: int, push: int, videos: list[str]) -> dict:
        tasks = {"reach": {"episodes": 10, "successes": reach}, "push": {"episodes": 10, "successes": push}}
        return {"tasks": tasks, "videos": videos}

    return {
        "name": "browser",
        "command": "anytraj benchmark --suite mw2 --seeds 2 --out runs/browser",
        "date": "2026-12-13",
        "config": {"suite": "mw2", "seeds": 2},
        "versions": {"anytraj": "0.1.0"},
        "methods": {
            method: {
                "description": f"{method} policy",
                "seeds": {
                    "0": seed(7, 3, [f"seed0/{method}/eval/videos/reach_ep00_success.mp4"]),
                    "1": seed(5, 2, []),
                },
            }
            for method in COLORS
        },
        "track_prediction": {
            "all": {"ade_px": 4.6, "fde_px": 7.4, "stay_ade_px": 6.1, "stay_fde_px": 10.4, "windows": 40}
        },
        "stages": [{"name": "collect", "seconds": 590.2, "skipped": False}],
        "notes": ["A report written by the test."],
    }


def _check_page(page: dict, html_path: Path, screenshot: Path) -> None:
    """What every report must show in the browser."""
    assert page["problems"] == [], "\n".join(page["problems"])
    assert page["title"].startswith("Benchmark report")
    success = page["tables"][0]
    assert success["header"][0] == "task" and len(success["header"]) >= 2 and success["rows"] >= 2
    charts = [img for img in page["images"] if img["cls"] == "chart"]
    assert len(charts) == 1 and charts[0]["complete"] and charts[0]["naturalWidth"] > 0, page["images"]
    embedded = html_path.read_text().count('src="data:video/mp4;base64,')
    assert embedded > 0 and len(page["videos"]) == embedded
    for video in page["videos"]:
        where = video["caption"]
        assert video["error"] is None and "failure" not in video, (where, video)
        assert video["readyState"] >= 2, (where, video)  # HAVE_CURRENT_DATA: a frame is decoded
        assert video["videoWidth"] > 0 and video["videoHeight"] > 0 and video["playedTo"] > 0, (where, video)
        assert video["pixels"]["minAlpha"] == 255, (where, video)
    assert screenshot.read_bytes().startswith(PNG_MAGIC)


def test_written_report_in_chromium(tmp_path):
    results = _results()
    for method, color in COLORS.items():
        write_video(_video(color, *SIZES[method]), tmp_path / results["methods"][method]["seeds"]["0"]["videos"][0])
    _, html_path = write_report(results, tmp_path)
    page = browser.inspect_page(html_path, tmp_path / "report.png")
    _check_page(page, html_path, tmp_path / "report.png")

    assert page["tables"][0]["header"] == ["task", *COLORS] and page["tables"][0]["rows"] == 3  # 2 tasks + mean
    chart = next(img for img in page["images"] if img["cls"] == "chart")
    assert chart["naturalWidth"] == Image.open(tmp_path / "success.png").width
    videos = {video["caption"].split(":")[0]: video for video in page["videos"]}
    assert set(videos) == set(COLORS)
    for method, color in COLORS.items():
        height, width = SIZES[method]
        video = videos[method]
        assert (video["videoHeight"], video["videoWidth"]) == (height + height % 2, width + width % 2)
        assert video["duration"] == pytest.approx(2.0, abs=0.15)  # 20 frames at 10 fps
        # H.264 in yuv420p is lossy and sub-samples colour: a few levels off on a plain background
        assert np.abs(np.subtract(video["pixels"]["corner"], color)).max() <= 10, (method, video["pixels"])
        assert video["pixels"]["lumaStd"] > 5  # the white square is there too


@pytest.mark.skipif(not COMMITTED_REPORT.exists(), reason=f"{COMMITTED_REPORT} is not in this checkout")
def test_committed_report_in_chromium(tmp_path):
    """The committed mw10 report: real rollout videos written by the evaluation runner."""
    page = browser.inspect_page(COMMITTED_REPORT, tmp_path / "report.png")
    _check_page(page, COMMITTED_REPORT, tmp_path / "report.png")
    for video in page["videos"]:
        assert video["pixels"]["lumaStd"] > 10, video  # a rendered scene, not a blank frame


def test_broken_page_is_caught(tmp_path):
    """The checks themselves: a console error, an uncaught exception and videos that cannot be decoded
    are reported, within the timeout."""
    good = write_video(_video(COLORS["atm"], 32, 32), tmp_path / "good.mp4").read_bytes()
    tags = [
        f'<video muted src="data:video/mp4;base64,{base64.b64encode(data).decode()}"></video>'
        for data in (good, good[: len(good) // 3], b"not a video")
    ]
    page_path = tmp_path / "broken.html"
    page_path.write_text("<!DOCTYPE html><html><body>" + "".join(tags) +
                         "<script>console.error('boom'); throw new Error('uncaught');</script></body></html>")  # fmt: skip
    page = browser.inspect_page(page_path, video_timeout_s=3)
    assert page["problems"][0] == "console: boom" and page["problems"][1].startswith("exception: Error: uncaught")
    assert [v.get("failure") is None and v["error"] is None for v in page["videos"]] == [True, False, False]
    assert "DEMUXER_ERROR" in page["videos"][2]["error"]
