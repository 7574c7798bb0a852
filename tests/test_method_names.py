"""Shared code names no method: a method's name (a registered policy or an ablation variant), ATM's `bc_mode` and
imports of a plug-in's folder live in `policies/<name>/` only. What still leaks is listed below, file by file, as
what is left to move (issue 30); the list may only shrink: an entry that no longer occurs fails too."""

from __future__ import annotations

import ast
from pathlib import Path

from anytraj.benchmark.config import BenchmarkConfig
from anytraj.policies import available_policies
from anytraj.policies.ablations import ablation_variants, registered_ablations

SRC = Path(__file__).resolve().parents[1] / "src" / "anytraj"
PLUGINS = ("atm", "dp", "r3m", "unipi", "vpt")  # the built-in plug-in folders under policies/

# file (relative to src/anytraj) -> the method names it still holds, and why they are not moved yet
STILL_NAMED = {
    # the shared network's tracks-off switch (BC = ATM's network, tracks zeroed) is still named after BC
    "policies/common/configuration_track_policy.py": {"bc_mode"},
    "policies/common/modeling_track_policy.py": {"bc_mode"},
}


def method_names() -> set[str]:
    config = BenchmarkConfig()
    variants = {v.name for group in registered_ablations() for v in ablation_variants(group, config)}
    return set(available_policies()) | variants


def names_in(path: Path, names: set[str]) -> set[str]:
    """The method names `path`'s code holds as string literals (not docstrings), `bc_mode` attributes, and the
    plug-in modules it imports."""
    tree = ast.parse(path.read_text(), filename=str(path))
    docstrings = {id(n.value) for n in ast.walk(tree) if isinstance(n, ast.Expr) and isinstance(n.value, ast.Constant)}
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docstrings:
            if node.value in names:
                found.add(node.value)
        elif isinstance(node, ast.Attribute) and node.attr == "bc_mode":
            found.add("bc_mode")
        elif isinstance(node, ast.ImportFrom) and node.module:
            parts = node.module.split(".")
            if parts[:2] == ["anytraj", "policies"] and len(parts) > 2 and parts[2] in PLUGINS:
                found.add(".".join(parts[:3]))
    return found


def shared_files() -> list[Path]:
    plugin_dirs = [SRC / "policies" / name for name in PLUGINS]
    return [p for p in sorted(SRC.rglob("*.py")) if not any(d in p.parents for d in plugin_dirs)]


def test_shared_code_names_no_method_beyond_the_known_leaks():
    names = method_names()
    assert {"atm", "bc", "unipi", "atm_own_videos"} <= names  # the scan looks for the real names
    found = {p.relative_to(SRC).as_posix(): names_in(p, names) for p in shared_files()}
    leaks = {f: sorted(n - STILL_NAMED.get(f, set())) for f, n in found.items() if n - STILL_NAMED.get(f, set())}
    assert not leaks, f"method knowledge outside policies/<name>/ (declare it in the plug-in instead): {leaks}"
    gone = {f: sorted(n - found.get(f, set())) for f, n in STILL_NAMED.items() if n - found.get(f, set())}
    assert not gone, f"no longer named there: remove them from STILL_NAMED: {gone}"


def test_the_scan_finds_a_name_a_bc_mode_and_a_plugin_import(tmp_path):
    leaky = tmp_path / "leaky.py"
    leaky.write_text('"""atm in a docstring is fine."""\nfrom anytraj.policies.vpt.policy import VPTPolicy\n'
                     'METHODS = ("atm", "other")\nif cfg.bc_mode:\n    pass\n')  # fmt: skip
    assert names_in(leaky, {"atm", "bc"}) == {"atm", "bc_mode", "anytraj.policies.vpt"}
