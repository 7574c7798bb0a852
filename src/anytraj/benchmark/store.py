"""A results folder meant to be committed: finished benchmark entries that accumulate across machines.

    <results>/
      entries/<method>/seed<S>/entry.json     fingerprints, stage configs, date, command, versions
      entries/<method>/seed<S>/eval.json      the closed-loop evaluation (videos/ beside it, seed 0)
      entries/<method>/seed<S>/offline.json   the held-out action error
      entries/<method>/seed<S>/policy/        the trained policy (when small; else only its fingerprint)
      upstream/<stage>/entry.json + files     e.g. the track transformer's checkpoint and its held-out error
      results.json, report.md, report.html, success.png   rebuilt from every entry
      superseded/<method>-<date>/seed<S>/      entries of a method whose code has changed since (kept, not shown)
      superseded.json                          why each was set aside, and when
      .claims/<key>.claim                      who is making an entry or stage now (benchmark/claims.py)

A benchmark pointed at the folder (`--results DIR`) skips every (method, seed) whose entry carries
the fingerprint it would compute, restores a stored upstream checkpoint instead of retraining it,
and regenerates only what later stages need (collection is deterministic). Fingerprints are
hashes of configurations, never of machine-specific paths, so they agree on every machine.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

from anytraj.atomic import copy_folder, write_bytes_atomic, write_json_atomic
from anytraj.benchmark.stages import FINGERPRINT_SCHEMA

# A policy checkpoint up to this size is stored with its entry (the small presets: ~4 MB).
MAX_STORED_CHECKPOINT_BYTES = 8 * 2**20


def read_json(path: Path) -> dict[str, Any] | None:
    """A stored JSON file, or None when it is missing or torn."""
    try:
        return json.loads(path.read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return None


def read_jsonl(path: Path) -> list[dict[str, Any]]:
    """A stored metrics.jsonl up to its first torn line; [] when it is missing."""
    if not path.is_file():
        return []
    entries = []
    for line in path.read_text().splitlines():
        try:
            entries.append(json.loads(line))
        except json.JSONDecodeError:
            break
    return entries


def _siblings_referenced(checkpoint: Path) -> list[str]:
    """Folders beside a checkpoint that its config.json points to as "../<name>"."""
    meta = read_json(checkpoint / "config.json") or {}
    return [
        v.removeprefix("../")
        for v in meta.values()
        if isinstance(v, str) and v.startswith("../") and (checkpoint.parent / v.removeprefix("../")).is_dir()
    ]


class ResultsStore:
    """The entries under one results folder (see the module docstring)."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)

    # -- (method, seed) entries ----------------------------------------------------------------
    def entry_dir(self, method: str, seed: int) -> Path:
        return self.root / "entries" / method / f"seed{seed}"

    def entry(self, method: str, seed: int) -> dict[str, Any] | None:
        """The entry of (method, seed) with both its files present, or None."""
        folder = self.entry_dir(method, seed)
        info = read_json(folder / "entry.json")
        if info is None or not (folder / "eval.json").exists() or not (folder / "offline.json").exists():
            return None
        return info

    def matching(self, method: str, seed: int, eval_fingerprint: str) -> dict[str, Any] | None:
        info = self.entry(method, seed)
        return info if info is not None and info.get("eval_fingerprint") == eval_fingerprint else None

    def save_entry(
        self,
        method: str,
        seed: int,
        info: dict[str, Any],
        eval_json: Path,
        offline_json: Path,
        videos: Path | None,
        policy_dir: Path | None,
        metrics: Path | None = None,
    ) -> Path:
        """Write one finished (method, seed): entry.json last, so a torn save is no entry. `metrics`: the
        policy's training curve (metrics.jsonl), kept beside it."""
        folder = self.entry_dir(method, seed)
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "entry.json").unlink(missing_ok=True)
        result = json.loads(eval_json.read_text())
        stored_videos = folder / "videos"
        shutil.rmtree(stored_videos, ignore_errors=True)
        for episode in result["episodes"]:
            if episode.get("video") and videos is not None:
                source = Path(episode["video"])
                if source.is_file():
                    stored_videos.mkdir(exist_ok=True)
                    shutil.copy2(source, stored_videos / source.name)
                    episode["video"] = f"videos/{source.name}"  # relative to the entry folder
                else:
                    episode["video"] = None
        result["policy"] = f"{method}/seed{seed}"  # not a path of the machine that ran it
        write_json_atomic(folder / "eval.json", result)
        write_json_atomic(folder / "offline.json", json.loads(offline_json.read_text()))
        weights = None if policy_dir is None else policy_dir / "model.safetensors"
        stored = weights is not None and weights.exists() and weights.stat().st_size <= MAX_STORED_CHECKPOINT_BYTES
        if stored:
            copy_folder(policy_dir, folder / "policy")
            # what the checkpoint references beside it (ATM: "../track_transformer"), so that it loads from here
            for name in _siblings_referenced(policy_dir):
                copy_folder(policy_dir.parent / name, folder / name)
        else:
            shutil.rmtree(folder / "policy", ignore_errors=True)
        if metrics is not None:
            write_bytes_atomic(folder / "metrics.jsonl", metrics.read_bytes())
        info = {
            **info,
            "method": method,
            "seed": seed,
            "policy_stored": stored,
            "fingerprint_schema": FINGERPRINT_SCHEMA,
        }
        write_json_atomic(folder / "entry.json", info)
        return folder

    def restore_eval(self, method: str, seed: int, eval_json: Path, videos: Path) -> None:
        """Copy a stored evaluation into a run folder (video paths made absolute there)."""
        folder = self.entry_dir(method, seed)
        result = json.loads((folder / "eval.json").read_text())
        for episode in result["episodes"]:
            if episode.get("video"):
                source = folder / episode["video"]
                videos.mkdir(parents=True, exist_ok=True)
                shutil.copy2(source, videos / source.name)
                episode["video"] = str(videos / source.name)
        write_json_atomic(eval_json, result)

    def restore_offline(self, method: str, seed: int, offline_json: Path) -> None:
        write_json_atomic(offline_json, json.loads((self.entry_dir(method, seed) / "offline.json").read_text()))

    def entries(self) -> list[dict[str, Any]]:
        """Every complete entry, with its folder under "dir"."""
        found = []
        for info_path in sorted((self.root / "entries").glob("*/seed*/entry.json")):
            folder = info_path.parent
            info = self.entry(folder.parent.name, int(folder.name.removeprefix("seed")))
            if info is not None:
                found.append({**info, "dir": folder})
        return found

    def schema_mismatches(self) -> list[str]:
        """ "<method> seed <S> (schema N)" for every entry fingerprinted under another schema than this code's
        (an entry without the field is schema 1): its fingerprints can never match, whatever its configuration."""
        return [
            f"{e['method']} seed {e['seed']} (schema {e.get('fingerprint_schema', 1)})"
            for e in self.entries()
            if e.get("fingerprint_schema", 1) != FINGERPRINT_SCHEMA
        ]

    # -- superseded entries ----------------------------------------------------------------------------
    def supersede(self, method: str, reason: str, when: str) -> Path:
        """Set aside every entry of `method` (e.g. its network changed, so they can never match again): moved to
        superseded/<method>-<when>/ and recorded with `reason` in superseded.json. Returns the new folder."""
        source = self.root / "entries" / method
        if not source.is_dir() or not any(source.glob("seed*/entry.json")):
            raise ValueError(f"{self.root}: no entries of {method!r} to supersede (entries/{method}/ is empty)")
        if not reason.strip():
            raise ValueError("supersede: give the reason the entries are set aside (what changed)")
        target, n = self.root / "superseded" / f"{method}-{when}", 1
        while target.exists():  # a second time on one day
            n += 1
            target = self.root / "superseded" / f"{method}-{when}-{n}"
        records = self.superseded()  # read first: a corrupt file fails before anything moves
        seeds = sorted(int(f.parent.name.removeprefix("seed")) for f in source.glob("seed*/entry.json"))
        target.parent.mkdir(parents=True, exist_ok=True)
        source.rename(target)  # one rename: the entries are either here or there
        records.append(
            {
                "method": method,
                "seeds": seeds,
                "date": when,
                "reason": reason,
                "folder": str(target.relative_to(self.root)),
            }
        )
        write_json_atomic(self.root / "superseded.json", {"superseded": records})
        return target

    def superseded(self) -> list[dict[str, Any]]:
        """The records of superseded.json, oldest first (none: [])."""
        path = self.root / "superseded.json"
        if not path.exists():
            return []
        data = read_json(path)
        if not isinstance(data, dict) or not isinstance(data.get("superseded"), list):
            raise ValueError(f"{path}: expected a JSON object {{'superseded': [records]}}")
        return data["superseded"]

    # -- upstream stages (checkpoints and their diagnostics) ----------------------------------------
    def upstream_dir(self, stage: str) -> Path:
        return self.root / "upstream" / stage

    def upstream(self, stage: str, fingerprint: str) -> Path | None:
        """The stored folder of an upstream stage with this fingerprint, or None."""
        folder = self.upstream_dir(stage)
        info = read_json(folder / "entry.json")
        return folder if info is not None and info.get("fingerprint") == fingerprint else None

    def save_upstream(self, stage: str, fingerprint: str, files: dict[str, Path], info: dict[str, Any]) -> None:
        """Store `files` (name in the store -> file or folder in the run) under upstream/<stage>/."""
        folder = self.upstream_dir(stage)
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "entry.json").unlink(missing_ok=True)
        for name, source in files.items():
            if source.is_dir():
                copy_folder(source, folder / name)
            elif source.is_file():
                shutil.copy2(source, folder / name)
        write_json_atomic(folder / "entry.json", {**info, "stage": stage, "fingerprint": fingerprint})

    def restore_upstream(self, stage: str, files: dict[str, Path]) -> None:
        """Copy stored files (name in the store -> target in the run) back into a run folder."""
        folder = self.upstream_dir(stage)
        for name, target in files.items():
            source = folder / name
            target.parent.mkdir(parents=True, exist_ok=True)
            if source.is_dir():
                copy_folder(source, target)
            elif source.is_file():
                shutil.copy2(source, target)


SUPERSEDED_NOTE = "Superseded entries, kept in the results folder's superseded/ and not shown:"


def without_superseded(results: dict[str, Any], store: ResultsStore) -> dict[str, Any]:
    """`results` without the methods whose every entry was superseded, and with one note naming each record."""
    records = store.superseded()
    current = {e["method"] for e in store.entries()}
    for method in {r["method"] for r in records} - current:
        for key in ("methods", "offline_action_mse", "training"):
            (results.get(key) or {}).pop(method, None)
    notes = [n for n in results.get("notes", []) if not n.startswith(SUPERSEDED_NOTE)]
    if records:
        said = "; ".join(
            f"{r['method']} seeds {', '.join(map(str, r['seeds']))} ({r['date']}): {r['reason']}" for r in records
        )
        notes.append(f"{SUPERSEDED_NOTE} {said}.")
    results["notes"] = notes
    return results
