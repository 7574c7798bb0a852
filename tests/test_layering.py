"""Lower layers never import higher ones (DESIGN.md section 1), checked on the source with `ast`.

Every `import x` and `from x import y` counts, at module level or inside a function, relative
imports resolved; `from anytraj.pkg import name` counts as importing `anytraj.pkg.name` when that
is a module. Same-layer imports are allowed; the top-level `anytraj/__init__.py` is exempt, and
importing the root package itself (`from anytraj import __version__`) is allowed everywhere.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src"
PACKAGE = SRC / "anytraj"

# Bottom up. viz imports nothing above layer 2 (`viz predict` loads a track transformer), and policies draw
# their own rollout frames with it (`Policy.video_frame`), so it sits at 2.
LAYERS: dict[str, int] = {
    "argtypes": 0,
    "mkl_vendor": 0,
    "atomic": 0,
    "config_io": 0,
    "workers": 0,
    "client": 0,
    "data": 0,
    "envs": 1,
    "tracking": 1,
    "text": 1,
    "training": 2,
    "models": 2,
    "viz": 2,
    "policies": 3,
    "evaluation": 4,
    "interop": 4,
    "serving": 4,
    "benchmark": 5,
    "cli": 6,
}
FORBIDDEN: list[tuple[str, str, str]] = [
    ("data", "tracking", "the track sidecar format is a data concern: data/tracks_sidecar.py"),
]


def module_name(path: Path) -> str:
    parts = list(path.relative_to(SRC).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


MODULES: dict[str, Path] = {module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def imported_modules(path: Path, source: str | None = None) -> list[tuple[int, str]]:
    """(line, absolute module name) of every import in a file (or `source` placed at `path`), anywhere in it."""
    name = module_name(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = []
    for node in ast.walk(ast.parse(source or path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            for alias in node.names:
                sub = f"{target}.{alias.name}"
                found.append((node.lineno, sub if sub in MODULES else target))
    return sorted(found)


def layer_of(module: str) -> tuple[str, int] | None:
    """(top-level part, layer) of an anytraj module; None outside anytraj or for the root package."""
    parts = module.split(".")
    if parts[0] != "anytraj" or len(parts) < 2:
        return None
    top = parts[1]
    if top not in LAYERS:
        raise AssertionError(f"{module}: the part {top!r} of anytraj has no layer; add it to LAYERS in this test")
    return top, LAYERS[top]


def all_imports() -> list[tuple[str, int, str]]:
    """(importing module, line, imported module) over every module but the exempt root."""
    return [
        (module, line, imported)
        for module, path in MODULES.items()
        if module != "anytraj"
        for line, imported in imported_modules(path)
        if imported.split(".")[0] == "anytraj"
    ]


def test_every_part_of_the_package_has_a_layer():
    for module in MODULES:
        if module != "anytraj":
            layer_of(module)  # raises for an unlayered part


def upward_imports(imports: list[tuple[str, int, str]]) -> list[str]:
    """A message for every (module, line, imported) that goes to a higher layer."""
    messages = []
    for module, line, imported in imports:
        (mine, my_layer), target = layer_of(module), layer_of(imported)
        if target is not None and target[1] > my_layer:
            where = MODULES[module].relative_to(SRC) if module in MODULES else module
            messages.append(
                f"{module} ({where}:{line}; {mine}, layer {my_layer}) imports {imported} ({target[0]}, layer {target[1]})"
            )
    return messages


def test_no_module_imports_a_higher_layer():
    violations = upward_imports(all_imports())
    assert not violations, "lower layers must not import higher ones:\n" + "\n".join(violations)


def test_an_upward_import_is_reported_with_both_modules_and_layers():
    (message,) = upward_imports([("anytraj.data.probe", 7, "anytraj.benchmark.pipeline"),
                                 ("anytraj.viz.probe", 3, "anytraj.models.modeling_track_transformer")])  # fmt: skip
    assert message == (
        "anytraj.data.probe (anytraj.data.probe:7; data, layer 0) imports anytraj.benchmark.pipeline (benchmark, layer 5)"
    )


@pytest.mark.parametrize(("low", "high", "why"), FORBIDDEN, ids=[f"{a} -> {b}" for a, b, _ in FORBIDDEN])
def test_forbidden_imports(low, high, why):
    bad = [
        f"{module} ({MODULES[module].relative_to(SRC)}:{line}) imports {imported}"
        for module, line, imported in all_imports()
        if layer_of(module)[0] == low and (layer_of(imported) or ("", 0))[0] == high
    ]
    assert not bad, f"{low} must never import {high} ({why}):\n" + "\n".join(bad)


def test_the_checker_sees_function_level_and_relative_imports():
    source = "from . import format\nfrom ..tracking import base\n\n\ndef f():\n    import anytraj.cli\n"
    probe = PACKAGE / "data" / "probe.py"  # never written: only its place in the package matters
    assert imported_modules(probe, source) == [
        (1, "anytraj.data.format"),
        (2, "anytraj.tracking.base"),
        (6, "anytraj.cli"),
    ]
