"""The benchmark reports keep one section per CPU kind: numbers of different CPUs never share a table."""

from __future__ import annotations

import pytest

from anytraj.models.bench import SECTION_PREFIX, cpu_description, write_cpu_section

OTHER_CPU = f"{SECTION_PREFIX}Some Other CPU (AVX2, no native bf16)"


def test_a_run_replaces_its_own_cpu_section_and_keeps_the_others(tmp_path):
    out = tmp_path / "report.md"
    out.write_text(f"# Latency\n\nintro\n\n{OTHER_CPU}\n\nCommand: `old`\n\n| a |\n|---|\n| 1 |\n")
    write_cpu_section(out, "Latency", "Command: `first`\n\n### Sub\n\n| b |\n|---|\n| 2 |")
    text = write_cpu_section(out, "Latency", "Command: `second`\n\n| c |\n|---|\n| 3 |")
    assert text == out.read_text() and text.startswith("# Latency\n")
    here = f"{SECTION_PREFIX}{cpu_description()}"
    assert text.count(here) == 1 and text.count(OTHER_CPU) == 1
    assert "Command: `old`" in text and "| 1 |" in text  # the other CPU's numbers as they were
    assert "Command: `second`" in text and "`first`" not in text and "### Sub" not in text
    assert text.index(OTHER_CPU) < text.index(here)  # sections keep their order; a new CPU is appended


@pytest.mark.e2e
def test_the_policy_report_shows_the_default_precision_per_model(tmp_path, monkeypatch):
    from anytraj.evaluation.bench_policy import bench_policy, write_policy_report
    from anytraj.policies import bench_hooks
    from anytraj.training.precision import cpu_has_native_bf16

    seen = []

    def toy_bench(ctx: bench_hooks.BenchContext) -> bench_hooks.BenchSection:
        """A plug-in's section: it is handed the shared measurements and its lines and steps reach the report."""
        seen.append(ctx)
        steps = {("small", "Toy: its step"): {p: 1.0 + ctx.track_transformer_ms["small", p] for p in ctx.precisions}}
        return bench_hooks.BenchSection(lines=["### The toy policy", "", "toy line", ""], step_ms=steps)

    monkeypatch.setitem(bench_hooks._LATENCY, "toy", toy_bench)
    result = bench_policy(presets=("small",), repeats=1)
    text = write_policy_report(result, tmp_path / "policy.md", command="anytraj bench policy")
    assert cpu_description() in text and "### Default inference precision" in text
    assert "### Where the small step's time goes (fp32)" in text and "| `aten::" in text
    assert "### Diffusion Policy and ATM-DP" in text and "### The toy policy\n\ntoy line" in text
    row = result["rows"][0]
    assert "### On OpenVINO" in text and row["tt_openvino_ms"] > 0 and row["step_openvino_ms"] > 0
    assert seen[0].presets == ("small",) and seen[0].env_ms > 0
    if cpu_has_native_bf16():
        table = text[text.index("| preset | model | fp32 (ms)") :]
        # ATM's two models (each measured apart), Diffusion Policy's and ATM-DP's inference step, the toy's
        assert table.count("| small |") == 5 and "ATM's small step at the defaults: track transformer" in table
        assert "| small | Toy: its step |" in table
    else:
        assert "every model runs fp32" in text


@pytest.mark.e2e
def test_bench_training_times_data_compute_and_the_loop(tiny_dataset, tiny_tracks, tmp_path):
    from anytraj.cli import main

    out = tmp_path / "training.md"
    assert main(["bench", "training", "--dataset", tiny_dataset, "--models", "bc,track_transformer", "--steps", "1",
                 "--out", str(out)]) == 0  # fmt: skip
    text = out.read_text()
    assert f"{SECTION_PREFIX}{cpu_description()}" in text and "precision fp32" in text
    rows = [line for line in text.splitlines() if line.startswith(("| bc |", "| track_transformer |"))]
    assert len(rows) == 2
    for row in rows:
        cells = [c.strip() for c in row.strip("|").split("|")]
        gflop, data, compute, inline, prefetch = (float(c.replace(",", "")) for c in cells[3:8])
        assert gflop > 0 and data > 0 and compute > 0 and inline > 0 and prefetch > 0
        assert cells[8].endswith("x") and float(cells[8][:-1]) > 0  # the speed-up, from the unrounded rates


def test_bench_training_refuses_unknown_models_and_missing_data(tiny_dataset, tmp_path):
    from anytraj.cli import main

    # every registered policy that needs no upstream stage but the track transformer; VPT needs inverse dynamics
    with pytest.raises(SystemExit, match=r"--models takes atm, atm_dp, bc, dp, track_transformer, got \['vpt'\]"):
        main(["bench", "training", "--dataset", tiny_dataset, "--models", "vpt"])
    with pytest.raises(SystemExit, match=r"missing\.h5 does not exist"):
        main(["bench", "training", "--dataset", str(tmp_path / "missing.h5"), "--out", str(tmp_path / "t.md")])
    assert not (tmp_path / "t.md").exists()
