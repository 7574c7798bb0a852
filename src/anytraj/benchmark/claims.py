"""Claims on a results folder's work: two benchmark runs sharing one results folder never make the same
entry or upstream stage twice.

    with claim(results_root, "seed0-atm-<fingerprint>"):    # waits while another live run holds it
        ... restore it from the results folder, or make it and store it ...

A claim is a file `<results>/.claims/<key>.claim` created exclusively (O_CREAT | O_EXCL: one winner,
on any POSIX filesystem) holding the holder's host, pid and start time, and removed when the holder is
done, also on an error or Ctrl-C. A run that finds the claim taken waits, then looks again: by then
the holder has stored what it made, so the waiter restores it instead of making it. A claim whose
holder is a dead process of this host is taken over; a claim of another host cannot be checked from
here, so the waiter says which file to remove if that run is dead.
"""

from __future__ import annotations

import json
import os
import socket
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from datetime import UTC, datetime
from pathlib import Path

from anytraj.atomic import pid_alive

# Seconds between looks at a claim another run holds.
POLL_SECONDS = 2.0


@contextmanager
def claim(root: str | Path, key: str, log: Callable[[str], None] = print, poll: float = POLL_SECONDS) -> Iterator[None]:
    """Hold the claim `key` of results folder `root` for the duration of the block (see the module docstring)."""
    path = Path(root) / ".claims" / f"{key.replace('/', '__')}.claim"
    path.parent.mkdir(parents=True, exist_ok=True)
    said = False
    while not _take(path):
        holder = _holder(path)
        if holder == "gone":  # released meanwhile: try again
            continue
        if holder == "stale":  # torn long ago, or its holder died without removing it
            path.unlink(missing_ok=True)
            continue
        if not said:
            where = "" if holder["host"] == socket.gethostname() else f" on host {holder['host']}"
            log(
                f"[{key}] waiting for pid {holder['pid']}{where}, which has been making it since "
                f"{holder['started']} (if that run is dead, remove {path})"
            )
            said = True
        time.sleep(poll)
    try:
        yield
    finally:
        path.unlink(missing_ok=True)


def _take(path: Path) -> bool:
    """Create the claim file if nobody holds it; True when this process now does."""
    try:
        fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
    except FileExistsError:
        return False
    holder = {
        "host": socket.gethostname(),
        "pid": os.getpid(),
        "started": datetime.now(UTC).isoformat(timespec="seconds"),
    }
    with os.fdopen(fd, "w") as f:
        json.dump(holder, f)
    return True


def _holder(path: Path) -> dict | str:
    """Who holds the claim; "gone" when the file vanished, "stale" when it can be taken over: torn for longer
    than a write takes, not a claim, or held by a dead process of this host."""
    try:
        text = path.read_text()
        age = time.time() - path.stat().st_mtime
    except FileNotFoundError:
        return "gone"
    try:
        holder = json.loads(text)
    except (json.JSONDecodeError, UnicodeDecodeError):
        holder = None
    if not (isinstance(holder, dict) and isinstance(holder.get("pid"), int) and isinstance(holder.get("host"), str)):
        # being written this instant reads as torn: wait for it unless it is old
        return {"host": "?", "pid": "?", "started": "now"} if age < 10 else "stale"
    if holder["host"] == socket.gethostname() and not pid_alive(holder["pid"]):
        return "stale"
    return holder
