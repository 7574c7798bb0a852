"""The fingerprint schema: schema 1 hashes as before it existed (committed entries stay current), another schema
changes every fingerprint, and a results folder names the entries stored under another schema."""

from __future__ import annotations

import hashlib
import json

from anytraj.atomic import write_json_atomic
from anytraj.benchmark import stages
from anytraj.benchmark.stages import fingerprint
from anytraj.benchmark.store import ResultsStore


def test_schema_1_is_the_hash_committed_entries_were_made_with():
    config, upstream = {"lr": 5e-4, "steps": 600}, ["abc"]
    before = hashlib.sha256(
        json.dumps({"name": "train/atm", "config": config, "upstream": upstream}, sort_keys=True).encode()
    ).hexdigest()[:16]
    assert stages.FINGERPRINT_SCHEMA == 1
    assert fingerprint("train/atm", config, upstream) == before
    assert fingerprint("train/atm", config, upstream, schema=2) != before


def test_the_store_names_entries_of_another_schema(tmp_path, monkeypatch):
    store = ResultsStore(tmp_path)
    for method, schema in (("atm", None), ("bc", 2)):
        folder = store.entry_dir(method, 0)
        info = {"method": method, "seed": 0, "eval_fingerprint": "f"}
        if schema is not None:
            info["fingerprint_schema"] = schema
        write_json_atomic(folder / "entry.json", info)
        write_json_atomic(folder / "eval.json", {})
        write_json_atomic(folder / "offline.json", {})
    assert store.schema_mismatches() == ["bc seed 0 (schema 2)"]  # no field: schema 1, this code's
    monkeypatch.setattr("anytraj.benchmark.store.FINGERPRINT_SCHEMA", 2)
    assert store.schema_mismatches() == ["atm seed 0 (schema 1)"]
