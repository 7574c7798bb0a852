"""Open a benchmark report.html in headless Chromium: what the browser saw, and a PNG screenshot.

    python scripts/screenshot_report.py docs/results/mw10/report.html docs/images/report.png

Drives Debian's `chromium` over the Chrome DevTools Protocol (its `--remote-debugging-port`
websocket, through the `websockets` package the project already depends on): no driver binary,
nothing downloaded. `inspect_page` is also what tests/test_report_browser.py checks a report with.
"""

from __future__ import annotations

import argparse
import base64
import contextlib
import itertools
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from websockets.sync.client import connect

# Headless, and quiet on the network: without the background-networking flags Chromium keeps
# trying to reach Google's servers, which a closed network refuses (and logs as errors).
FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--no-default-browser-check",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-extensions",
    "--disable-dev-shm-usage",  # containers often have a small /dev/shm; Chromium crashes when it runs out
    "--mute-audio",
    "--hide-scrollbars",
    "--autoplay-policy=no-user-gesture-required",
)

# Per <video>: wait until it has decoded its first frame (readyState >= HAVE_CURRENT_DATA), play it,
# muted, until a later frame is shown, seek back to the start, and measure that first frame's pixels
# on a canvas: the mean colour of its top-left 8 x 8 block, its least alpha and its luminance spread.
_VIDEOS_JS = """
async (timeoutMs) => {
  const within = (promise, what) => Promise.race([promise, new Promise((_, reject) =>
    setTimeout(() => reject(new Error(`${what}: nothing after ${timeoutMs} ms`)), timeoutMs))]);
  const once = (v, event) => new Promise((resolve, reject) => {
    if (v.error) return reject(new Error(`media error before ${event}`));
    v.addEventListener(event, resolve, {once: true});
    v.addEventListener("error", () => reject(new Error(`media error while waiting for ${event}`)), {once: true});
  });
  const laterFrame = (v) => new Promise((resolve) => {
    const tick = () => (v.currentTime > 0 ? resolve() : v.requestVideoFrameCallback(tick));
    v.requestVideoFrameCallback(tick);
  });
  const pixels = (v) => {
    const canvas = document.createElement("canvas");
    canvas.width = v.videoWidth;
    canvas.height = v.videoHeight;
    const context = canvas.getContext("2d");
    context.drawImage(v, 0, 0);
    const data = context.getImageData(0, 0, canvas.width, canvas.height).data;
    const corner = [0, 0, 0];
    let minAlpha = 255, sum = 0, sumSq = 0;
    for (let i = 0; i < data.length; i += 4) {
      const luma = 0.299 * data[i] + 0.587 * data[i + 1] + 0.114 * data[i + 2];
      sum += luma; sumSq += luma * luma; minAlpha = Math.min(minAlpha, data[i + 3]);
      const x = (i / 4) % canvas.width, y = Math.floor(i / 4 / canvas.width);
      if (x < 8 && y < 8) for (let c = 0; c < 3; c++) corner[c] += data[i + c] / 64;
    }
    const n = data.length / 4;
    return {corner, minAlpha, lumaStd: Math.sqrt(Math.max(sumSq / n - (sum / n) ** 2, 0))};
  };
  const check = async (v) => {
    const caption = v.closest("figure")?.querySelector("figcaption");
    const out = {caption: caption ? caption.textContent : null};
    try {
      if (v.readyState < 2) await within(once(v, "loadeddata"), "first frame");
      out.readyState = v.readyState;
      await within(v.play(), "play()");
      await within(laterFrame(v), "a later frame");
      v.pause();
      out.playedTo = v.currentTime;
      const seeked = once(v, "seeked");
      v.currentTime = 0;
      await within(seeked, "seek to the start");
      out.pixels = pixels(v);
    } catch (e) {
      out.failure = String(e);
    }
    return {...out, videoWidth: v.videoWidth, videoHeight: v.videoHeight, duration: v.duration,
            error: v.error ? `${v.error.code} ${v.error.message}` : null};
  };
  return Promise.all([...document.querySelectorAll("video")].map(check));
}
"""

# The page's structure: its tables (header cells), and its images once loaded.
_PAGE_JS = """
() => ({
  title: document.title,
  tables: [...document.querySelectorAll("table")].map((t) => ({
    header: [...t.querySelectorAll("tr:first-child th")].map((th) => th.textContent),
    rows: t.querySelectorAll("tr").length - 1,
  })),
  images: [...document.images].map((img) => ({cls: img.className, alt: img.alt, complete: img.complete,
                                               naturalWidth: img.naturalWidth, naturalHeight: img.naturalHeight})),
})
"""


def find_chromium() -> str | None:
    """The Chromium (or Chrome) binary on PATH, or None."""
    for name in ("chromium", "chromium-browser", "google-chrome"):
        if path := shutil.which(name):
            return path
    return None


class Chromium:
    """One headless Chromium with one page, driven over the DevTools protocol (flat sessions)."""

    def __init__(self, binary: str | None = None, width: int = 1200, height: int = 900, timeout: float = 20.0):
        binary = binary or find_chromium()
        if binary is None:
            raise FileNotFoundError("no chromium on PATH (Debian: apt-get install chromium)")
        self.timeout = timeout
        self.events: list[dict] = []
        self._ids = itertools.count(1)
        self._session: str | None = None
        self._ws = None
        # Undone in reverse order by close(): the socket, the browser, the log file, the profile folder.
        self._cleanup = contextlib.ExitStack()
        self._profile = self._cleanup.enter_context(tempfile.TemporaryDirectory(prefix="anytraj-chromium-"))
        self._log = self._cleanup.enter_context(open(Path(self._profile) / "chromium.log", "wb"))  # noqa: SIM115
        args = [binary, *FLAGS, f"--window-size={width},{height}", "--remote-debugging-port=0"]
        args += [f"--user-data-dir={self._profile}", "about:blank"]
        # Its own process group, so that close() can end the browser and all its helper processes.
        self._proc = subprocess.Popen(args, stdout=self._log, stderr=subprocess.STDOUT, start_new_session=True)
        self._cleanup.callback(self._end_browser)
        try:
            url = self._browser_url()
            self._ws = self._cleanup.enter_context(connect(url, max_size=None, proxy=None, open_timeout=timeout))
            target = self.send("Target.createTarget", url="about:blank")["targetId"]
            self._session = self.send("Target.attachToTarget", targetId=target, flatten=True)["sessionId"]
        except BaseException:
            self.close()
            raise

    def _browser_url(self) -> str:
        # With port 0 Chromium picks a free port and writes it, and the browser's path, to this file.
        port_file = Path(self._profile) / "DevToolsActivePort"
        end = time.monotonic() + self.timeout
        while time.monotonic() < end:
            if self._proc.poll() is not None:
                raise RuntimeError(f"chromium exited with {self._proc.returncode}:\n{self.log()}")
            lines = port_file.read_text().split() if port_file.exists() else []
            if len(lines) == 2:
                return f"ws://127.0.0.1:{lines[0]}{lines[1]}"
            time.sleep(0.05)
        raise TimeoutError(f"chromium did not open its DevTools port in {self.timeout} s:\n{self.log()}")

    def log(self) -> str:
        """What Chromium printed so far."""
        self._log.flush()
        return (Path(self._profile) / "chromium.log").read_text(errors="replace")

    def _recv(self, deadline: float) -> dict:
        left = deadline - time.monotonic()
        if left <= 0:
            raise TimeoutError("no answer from chromium in time")
        return json.loads(self._ws.recv(timeout=left))

    def send(self, method: str, timeout: float | None = None, **params: Any) -> dict:
        """Run one protocol command (on the page once attached); events that arrive meanwhile are kept."""
        message: dict[str, Any] = {"id": next(self._ids), "method": method, "params": params}
        if self._session:
            message["sessionId"] = self._session
        self._ws.send(json.dumps(message))
        deadline = time.monotonic() + (timeout or self.timeout)
        while True:
            reply = self._recv(deadline)
            if reply.get("id") == message["id"]:
                if "error" in reply:
                    raise RuntimeError(f"{method}: {reply['error']}")
                return reply.get("result", {})
            if "method" in reply:
                self.events.append(reply)

    def wait_event(self, method: str, timeout: float | None = None) -> dict:
        """The first event called `method` received since the last wait for it."""
        deadline = time.monotonic() + (timeout or self.timeout)
        while True:
            for event in self.events:
                if event["method"] == method and not event.get("_seen"):
                    event["_seen"] = True
                    return event
            reply = self._recv(deadline)
            if "method" in reply:
                self.events.append(reply)

    def evaluate(self, function: str, *args: Any, timeout: float | None = None) -> Any:
        """Call a JavaScript function (source text) in the page, await it, and return its JSON value."""
        expression = f"({function})({', '.join(json.dumps(a) for a in args)})"
        result = self.send(
            "Runtime.evaluate", timeout=timeout, expression=expression, awaitPromise=True, returnByValue=True
        )
        if "exceptionDetails" in result:
            raise RuntimeError(f"script failed: {result['exceptionDetails']}")
        return result["result"].get("value")

    def open(self, url: str) -> None:
        """Navigate to `url` and wait for its load event, with console, log and network events recorded."""
        for domain in ("Page", "Runtime", "Log", "Network"):
            self.send(f"{domain}.enable")
        self.send("Page.navigate", url=url)
        self.wait_event("Page.loadEventFired")

    def screenshot(self, path: str | Path, height: int | None = None) -> Path:
        """A PNG of the page: the whole page, or its top `height` CSS pixels."""
        size = self.send("Page.getLayoutMetrics")["cssContentSize"]
        clip = {"x": 0, "y": 0, "width": size["width"], "height": min(height or size["height"], size["height"])}
        shot = self.send("Page.captureScreenshot", format="png", captureBeyondViewport=True, clip={**clip, "scale": 1})
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(base64.b64decode(shot["data"]))
        return path

    def _end_browser(self) -> None:
        """Wait for the browser to quit; end its process group if it has not within 5 s."""
        try:
            self._proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            os.killpg(self._proc.pid, signal.SIGKILL)
            self._proc.wait()

    def close(self) -> None:
        try:
            if self._ws is not None:
                self._session = None
                self.send("Browser.close", timeout=5)
        except Exception:
            pass  # the browser may close the socket before it answers
        self._cleanup.close()

    def __enter__(self) -> Chromium:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _problems(events: list[dict]) -> list[str]:
    """Console errors, uncaught exceptions, error log entries and requests that leave the file."""
    found = []
    for event in events:
        method, params = event["method"], event["params"]
        if method == "Runtime.consoleAPICalled" and params["type"] in ("error", "assert"):
            found.append("console: " + " ".join(str(a.get("value", a.get("description"))) for a in params["args"]))
        elif method == "Runtime.exceptionThrown":
            details = params["exceptionDetails"]
            found.append("exception: " + details.get("exception", {}).get("description", details["text"]))
        elif method == "Log.entryAdded" and params["entry"]["level"] == "error":
            found.append(f"log ({params['entry']['source']}): {params['entry']['text']}")
        elif method == "Network.requestWillBeSent":
            url = params["request"]["url"]
            if url.split(":", 1)[0] not in ("file", "data", "about", "blob"):
                found.append(f"request outside the page: {url[:200]}")
    return found


def inspect_page(
    path: str | Path, screenshot: str | Path | None = None, height: int | None = None, video_timeout_s: float = 10.0
) -> dict:
    """Open a local HTML file in headless Chromium; returns its title, tables, images and videos as the
    browser saw them, and `problems` (console errors, exceptions, outside requests); writes a screenshot."""
    url = Path(path).resolve().as_uri()
    with Chromium() as browser:
        browser.open(url)
        page = browser.evaluate(_PAGE_JS)
        page["videos"] = browser.evaluate(_VIDEOS_JS, 1000 * video_timeout_s, timeout=4 * video_timeout_s + 10)
        if screenshot is not None:
            page["screenshot"] = str(browser.screenshot(screenshot, height))
        page["problems"] = _problems(browser.events)
    return page


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("report", help="the report.html to open")
    parser.add_argument("png", help="where to write the screenshot")
    parser.add_argument("--height", type=int, default=None, help="only the top HEIGHT CSS pixels (default: all)")
    args = parser.parse_args(argv)
    page = inspect_page(args.report, args.png, args.height)
    failed = [v for v in page["videos"] if v.get("failure") or v["error"]]
    for video in page["videos"]:
        print(f"video {video['caption']}: {video['videoWidth']}x{video['videoHeight']}, readyState "
              f"{video.get('readyState')}, {video.get('failure') or video['error'] or 'plays'}")  # fmt: skip
    for problem in page["problems"]:
        print("problem:", problem, file=sys.stderr)
    print(f"wrote {args.png}")
    return 1 if page["problems"] or failed else 0


if __name__ == "__main__":
    sys.exit(main())
