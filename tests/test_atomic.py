"""anytraj.atomic: a target is either its old content or its complete new one, never half; temporaries of
dead writers are found and removed, those of live ones kept."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from anytraj.atomic import (
    atomic_file,
    atomic_folder,
    is_stale,
    remove_stale_temporaries,
    tmp_sibling,
    write_json_atomic,
    writer_pid,
)


def _leftovers(folder):
    return [p.name for p in folder.iterdir() if ".tmp-" in p.name or p.name.endswith(".old")]


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    target = tmp_path / "entry.json"
    write_json_atomic(target, {"a": 1})
    with pytest.raises(RuntimeError, match="disk on fire"), atomic_file(target) as tmp:
        tmp.write_text('{"a": 2, "half')
        raise RuntimeError("disk on fire")
    assert json.loads(target.read_text()) == {"a": 1}
    assert not _leftovers(tmp_path)


def test_the_temporary_is_hidden_and_keeps_the_suffix_only_when_asked(tmp_path):
    plain, suffixed = tmp_sibling(tmp_path / "x.h5"), tmp_sibling(tmp_path / "x.npz", keep_suffix=True)
    assert plain.name.startswith(".x.h5.tmp-") and not plain.name.endswith(".h5")
    assert suffixed.name.endswith(".npz") and writer_pid(plain) == writer_pid(suffixed) == os.getpid()
    with atomic_file(tmp_path / "labels.npz", keep_suffix=True) as tmp:
        np.savez(tmp, a=np.arange(3))  # np.savez would append .npz to a name without it
    assert np.load(tmp_path / "labels.npz")["a"].tolist() == [0, 1, 2]
    assert not _leftovers(tmp_path)


def test_a_folder_is_swapped_whole_and_a_failure_keeps_the_old_one(tmp_path):
    target = tmp_path / "best"
    with atomic_folder(target) as tmp:
        (tmp / "weights").write_text("v1")
    with pytest.raises(KeyboardInterrupt), atomic_folder(target) as tmp:
        (tmp / "weights").write_text("v2, half")
        raise KeyboardInterrupt
    assert (target / "weights").read_text() == "v1"
    with atomic_folder(target) as tmp:
        (tmp / "weights").write_text("v2")
    assert (target / "weights").read_text() == "v2" and not _leftovers(tmp_path)


def test_stale_temporaries_of_dead_writers_go_and_live_ones_stay(tmp_path):
    dead = 2**22 + 12345  # above this machine's pid_max: no such process
    stale_file = tmp_path / f".entry.json.tmp-{dead}-0badc0de"
    stale_file.write_text("{")
    live = tmp_path / f".entry.json.tmp-{os.getppid()}-11111111"  # pytest's parent is alive
    live.write_text("{")
    (tmp_path / ".best.old").mkdir()  # a swap killed between its renames: the previous folder, complete
    assert is_stale(stale_file) and not is_stale(live) and writer_pid(tmp_path / "entry.json") is None
    touched = remove_stale_temporaries(tmp_path, ["entry.json", "best"])
    assert sorted(p.name for p in touched) == sorted([stale_file.name, ".best.old"])
    assert live.exists() and (tmp_path / "best").is_dir() and not stale_file.exists()
