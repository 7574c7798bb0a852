"""Superseding a method's entries in a results folder: moved aside whole, recorded, named in the report's
notes and no longer shown; bad requests fail before anything moves."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from anytraj.atomic import write_json_atomic
from anytraj.benchmark.store import SUPERSEDED_NOTE, ResultsStore, without_superseded
from anytraj.cli import main

MW10 = Path(__file__).resolve().parents[1] / "docs" / "results" / "mw10"


def _entry(store: ResultsStore, method: str, seed: int) -> None:
    folder = store.entry_dir(method, seed)
    write_json_atomic(folder / "entry.json", {"method": method, "seed": seed, "eval_fingerprint": "f"})
    write_json_atomic(folder / "eval.json", {})
    write_json_atomic(folder / "offline.json", {})


def test_superseded_entries_move_whole_and_are_recorded(tmp_path):
    store = ResultsStore(tmp_path)
    for method, seed in (("dp", 0), ("dp", 1), ("bc", 0)):
        _entry(store, method, seed)
    target = store.supersede("dp", "the encoder changed", "2026-12-24")
    assert target == tmp_path / "superseded" / "dp-2026-12-24"
    assert sorted(p.name for p in target.iterdir()) == ["seed0", "seed1"]
    assert [e["method"] for e in store.entries()] == ["bc"]
    assert store.superseded() == [{"method": "dp", "seeds": [0, 1], "date": "2026-12-24",
                                   "reason": "the encoder changed", "folder": "superseded/dp-2026-12-24"}]  # fmt: skip
    _entry(store, "dp", 0)  # re-made, then superseded again on the same day: a second folder
    assert store.supersede("dp", "again", "2026-12-24").name == "dp-2026-12-24-2"
    results = {"methods": {"dp": {}, "bc": {}}, "offline_action_mse": {"dp": {}, "bc": {}}, "notes": ["kept"]}
    without_superseded(results, store)
    assert list(results["methods"]) == ["bc"] and list(results["offline_action_mse"]) == ["bc"]
    assert results["notes"][0] == "kept" and results["notes"][1].startswith(SUPERSEDED_NOTE)
    assert "dp seeds 0, 1 (2026-12-24): the encoder changed; dp seeds 0 (2026-12-24): again" in results["notes"][1]
    assert without_superseded(results, store)["notes"] == results["notes"]  # one note, however often applied


def test_bad_supersede_requests_fail_before_anything_moves(tmp_path, capsys):
    store = ResultsStore(tmp_path)
    _entry(store, "dp", 0)
    with pytest.raises(ValueError, match="no entries of 'vpt' to supersede"):
        store.supersede("vpt", "x", "2026-12-24")
    with pytest.raises(ValueError, match="give the reason"):
        store.supersede("dp", " ", "2026-12-24")
    (tmp_path / "superseded.json").write_text("[1, 2")
    with pytest.raises(ValueError, match=r"superseded.json: expected a JSON object"):
        store.supersede("dp", "x", "2026-12-24")
    assert store.entry("dp", 0) is not None and not (tmp_path / "superseded").exists()
    (tmp_path / "superseded.json").unlink()
    assert main(["supersede", str(tmp_path), "dp", "--reason", "x"]) != 0
    assert "results.json does not exist" in capsys.readouterr().err
    assert store.entry("dp", 0) is not None


def test_the_command_re_renders_the_committed_report_without_the_method(tmp_path, capsys):
    folder = tmp_path / "mw10"
    shutil.copytree(MW10, folder)
    assert main(["supersede", str(folder), "vpt", "--reason", "a test of the command"]) == 0
    results = json.loads((folder / "results.json").read_text())
    assert "vpt" not in results["methods"] and "bc" in results["methods"]
    assert "vpt" not in results["health"] and "r3m" in results["health"]
    assert any("vpt seeds 0, 1" in n and "a test of the command" in n for n in results["notes"])
    report = (folder / "report.md").read_text()
    tables = [line for line in report.splitlines() if line.startswith("|")]
    assert "a test of the command" in report and not [line for line in tables if "| vpt" in line]
    assert any("| r3m" in line for line in tables)
    assert (folder / "superseded").is_dir() and not (folder / "entries" / "vpt").exists()
