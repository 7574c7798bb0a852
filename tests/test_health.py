"""Baseline health checks: each registered rule fails on the numbers a broken model produces and passes on a
working one's; a check whose input was not measured is "not measured", never a pass; the results assembly writes
each entry's health.json and the report marks a failed method in every table (`anytraj report`)."""

from __future__ import annotations

import json

import pytest

from anytraj.atomic import write_json_atomic
from anytraj.benchmark.health import FAILED_MARK, assemble_health
from anytraj.cli import main
from anytraj.policies.dp.health import dp_health
from anytraj.policies.health import MEAN_ACTION_METRIC, HealthInputs, flat_curve, summarize_health
from anytraj.policies.r3m.health import r3m_health
from anytraj.policies.unipi.health import unipi_health
from anytraj.policies.vpt.health import vpt_health


def _offline(**errors: dict[str, float]) -> dict[str, dict[int, dict]]:
    """method -> {seed 0: an offline record whose "all" holds the given variants}."""
    return {m: {0: {"split": "valid", "errors": {"all": {**v, "frames": 100}}}} for m, v in errors.items()}


def _inputs(method: str, pretraining: dict | None = None, curves: dict | None = None, config: dict | None = None,
            **errors: dict[str, float]) -> HealthInputs:  # fmt: skip
    return HealthInputs(method, 0, _offline(**errors), pretraining or {}, curves or {}, config)


MEAN_ACTION = {"inverse_dynamics": {"metrics": {MEAN_ACTION_METRIC: 1.0, "held-out action MSE, IDM": 0.13}}}


def test_diffusion_policy_fails_when_worse_than_the_mean_action_or_far_from_bc():
    broken = dp_health(_inputs("dp", MEAN_ACTION, dp={"mse": 1.34}, bc={"mse": 0.33}))
    assert [c.passed for c in broken] == [False, False]
    working = dp_health(_inputs("dp", MEAN_ACTION, dp={"mse": 0.40}, bc={"mse": 0.33}))
    assert [c.passed for c in working] == [True, True] and working[1].bar == pytest.approx(1.5 * 0.33)
    own = dp_health(_inputs("dp", {}, dp={"mse": 0.9, "mse_mean_action": 0.8}))  # the offline record's own bar
    assert own[0].passed is False and own[0].bar == 0.8
    unmeasured = dp_health(_inputs("dp", {}, dp={"mse": 0.4}))  # no mean-action measurement, no BC entry
    assert [c.passed for c in unmeasured] == [None, None] and summarize_health(
        [c.to_dict() for c in unmeasured]
    ) is None


def test_vpt_fails_when_its_pseudo_labels_do_not_help():
    assert vpt_health(_inputs("vpt", MEAN_ACTION, vpt={"mse": 0.336}, bc={"mse": 0.335}))[1].passed is False
    assert vpt_health(_inputs("vpt", MEAN_ACTION, vpt={"mse": 0.30}, bc={"mse": 0.335}))[1].passed is True
    bad_idm = {"inverse_dynamics": {"metrics": {MEAN_ACTION_METRIC: 1.0, "held-out action MSE, IDM": 1.2}}}
    assert vpt_health(_inputs("vpt", bad_idm, vpt={"mse": 0.3}, bc={"mse": 0.335}))[0].passed is False


def test_r3m_fails_an_encoder_still_learning_or_no_better_than_untrained():
    falling = [{"step": s, "train/loss": 7.0 - 0.005 * s} for s in range(50, 751, 50)]
    flat = [{"step": s, "train/loss": 2.0 + 1.0 / s} for s in range(50, 751, 50)]
    good = {"r3m_encoder": {"metrics": {"held-out time-contrastive accuracy": 0.84,
                                        "held-out time-contrastive accuracy, untrained encoder": 0.68}}}  # fmt: skip
    still_learning = r3m_health(_inputs("r3m", good, {"r3m_encoder": falling}))
    assert [c.passed for c in still_learning] == [True, False] and still_learning[1].value > 0.01
    assert [c.passed for c in r3m_health(_inputs("r3m", good, {"r3m_encoder": flat}))] == [True, True]
    untrained = {"r3m_encoder": {"metrics": {"held-out time-contrastive accuracy": 0.66,
                                             "held-out time-contrastive accuracy, untrained encoder": 0.68}}}  # fmt: skip
    assert r3m_health(_inputs("r3m", untrained, {"r3m_encoder": flat}))[0].passed is False
    assert flat_curve("x", [], "train/loss").passed is None  # no curve stored: not measured


def test_unipi_fails_noise_plans_and_a_policy_that_ignores_its_goals():
    def plans(generated: float, moving: float) -> dict:
        return {"video_model": {"metrics": {
            "held-out generation MSE": generated, "held-out MSE, copying the condition frame": 0.003,
            "held-out generation MSE, moving pixels": moving, "held-out MSE, copying, moving pixels": 0.05}}}  # fmt: skip

    noise = plans(0.08, 0.2)
    ignores = unipi_health(_inputs("unipi", noise, unipi={"mse": 0.34, "mse_true_frames": 0.335}, bc={"mse": 0.335}),
                           kind="video_model")  # fmt: skip
    assert [c.passed for c in ignores] == [False, False, False, False]
    good = plans(0.002, 0.03)
    uses = unipi_health(_inputs("unipi", good, unipi={"mse": 0.30, "mse_true_frames": 0.20}, bc={"mse": 0.335}),
                        kind="video_model")  # fmt: skip
    assert [c.passed for c in uses] == [True, True, True, True]
    # blurry plans can beat copying over all pixels (mostly static) and still not where the scene moves
    blurry = unipi_health(_inputs("unipi", plans(0.0025, 0.06), unipi={"mse": 0.3}, bc={"mse": 0.335}),
                          kind="video_model")  # fmt: skip
    assert [c.passed for c in blurry[:2]] == [True, False]
    # the plans are judged at the DDIM step count the policy samples with, kept in its config.json
    config = {"model_config": {"sample_steps": 2}, "sample_steps_held_out_mse": {"2": 0.0061, "10": 0.0138}}
    chosen = unipi_health(
        _inputs("unipi", noise, config=config, unipi={"mse": 0.3}, bc={"mse": 0.3}), kind="video_model"
    )
    assert chosen[0].value == 0.0061 and "2 DDIM steps" in chosen[0].detail


def _results_folder(root, dp_mse: float) -> None:
    """A results folder with bc and dp entries (seed 0) as the benchmark writes them, and the VPT stage's summary."""
    offline = _offline(bc={"mse": 0.33}, dp={"mse": dp_mse})
    results = {"name": "health", "methods": {}, "offline_action_mse": {}, "notes": [],
               "pretraining": {"inverse_dynamics": {"description": "", "summary": MEAN_ACTION["inverse_dynamics"]}}}  # fmt: skip
    for method in ("bc", "dp"):
        results["methods"][method] = {"policy": method, "description": method, "seeds": {"0": {
            "tasks": {"reach": {"episodes": 4, "successes": 1}}, "videos": []}}}  # fmt: skip
        results["offline_action_mse"][method] = {"0": offline[method][0]}
        folder = root / "entries" / method / "seed0"
        write_json_atomic(folder / "entry.json", {"method": method, "seed": 0})
        write_json_atomic(folder / "eval.json", {})
        write_json_atomic(folder / "offline.json", offline[method][0])
    write_json_atomic(root / "results.json", results)


def test_the_report_command_writes_health_and_marks_a_failed_baseline(tmp_path, capsys):
    _results_folder(tmp_path, dp_mse=1.34)
    assert main(["report", str(tmp_path)]) == 0
    results = json.loads((tmp_path / "results.json").read_text())
    assert results["health"]["dp"]["passed"] is False and "bc" not in results["health"]  # BC declares no checks
    stored = json.loads((tmp_path / "entries" / "dp" / "seed0" / "health.json").read_text())
    assert stored["passed"] is False and [c["passed"] for c in stored["checks"]] == [False, False]
    report = (tmp_path / "report.md").read_text()
    assert "## Baseline health" in report and f"| task | bc | dp {FAILED_MARK} |" in report
    assert f"dp {FAILED_MARK}" in (tmp_path / "report.html").read_text()
    _results_folder(tmp_path, dp_mse=0.40)  # a working one is not marked
    results = json.loads((tmp_path / "results.json").read_text())
    assert assemble_health(results, None)["dp"]["passed"] is True
    assert main(["report", str(tmp_path)]) == 0
    assert "| task | bc | dp |" in (tmp_path / "report.md").read_text()


def test_the_report_command_refuses_a_folder_without_results(tmp_path, capsys):
    assert main(["report", str(tmp_path)]) == 2
    assert "results.json does not exist" in capsys.readouterr().err
    (tmp_path / "results.json").write_text("{not json")
    assert main(["report", str(tmp_path)]) == 2
    assert "is not valid JSON" in capsys.readouterr().err
    assert not (tmp_path / "report.md").exists()
