"""Every sub-command has --help, and bad input exits 2 with a message naming the problem."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

import pytest

from anytraj.cli import build_parser, main

COMMANDS = [
    ["tasks"], ["collect"], ["info"], ["annotate"], ["import-videos"], ["train-tracks"], ["train-policy"],
    ["eval"], ["eval-offline"], ["eval-tracks"], ["benchmark"], ["cross-embodiment"], ["viz"], ["viz", "tracks"], ["viz", "predict"],
    ["viz", "attention"], ["bench"], ["bench", "collect"], ["bench", "tracking"], ["bench", "tracks"],
    ["bench", "policy"], ["bench", "unipi"], ["bench", "training"], ["export-lerobot"], ["import-lerobot"], ["import-libero"], ["serve"], ["report"], ["supersede"], ["carry"], ["train-upstream"],
]  # fmt: skip


def _subcommands(parser: argparse.ArgumentParser, prefix: tuple[str, ...] = ()) -> list[list[str]]:
    found = []
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, child in action.choices.items():
                found += [[*prefix, name], *_subcommands(child, (*prefix, name))]
    return found


def test_the_help_tests_cover_every_command():
    assert sorted(_subcommands(build_parser())) == sorted(COMMANDS)


@pytest.mark.parametrize("command", [[], *COMMANDS], ids=lambda c: " ".join(c) or "anytraj")
def test_every_command_has_help(command, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main([*command, "--help"])
    assert exit_info.value.code == 0
    assert "usage: anytraj" in capsys.readouterr().out


def test_help_shows_the_effective_training_defaults_and_the_registered_policies(capsys):
    from anytraj.models.training_track_transformer import TRACK_TRAIN_DEFAULTS
    from anytraj.policies import POLICY_TRAIN_DEFAULTS, available_policies

    with pytest.raises(SystemExit):
        main(["train-tracks", "--help"])
    text = " ".join(capsys.readouterr().out.split())  # argparse wraps lines
    assert f"learning rate (default: {TRACK_TRAIN_DEFAULTS['lr']})" in text
    assert f"(default: {TRACK_TRAIN_DEFAULTS['epochs']})" in text and "{track_train" not in text
    with pytest.raises(SystemExit):
        main(["train-policy", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert f"learning rate (default: {POLICY_TRAIN_DEFAULTS['lr']})" in text
    assert f"one of {', '.join(available_policies())}" in text
    with pytest.raises(SystemExit):
        main(["benchmark", "--help"])
    assert ", ".join(available_policies()) in " ".join(capsys.readouterr().out.split())


def test_bad_input_exits_2_with_a_clear_message(tmp_path, capsys):
    assert main(["info", str(tmp_path / "missing.h5")]) == 2
    assert "missing.h5" in capsys.readouterr().err
    assert main(["collect", "--tasks", "fly", "--out", str(tmp_path / "x.h5")]) == 2
    assert "unknown Meta-World task" in capsys.readouterr().err
    assert not (tmp_path / "x.h5").exists()


def test_train_policy_refuses_bc_with_another_policy(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["train-policy", str(tmp_path / "d.h5"), "--bc", "--policy", "atm", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("anytraj train-policy: error:") and "--bc" in err and "--policy atm" in err
    assert not out.exists()


def test_train_policy_refuses_two_track_transformers(tmp_path, capsys):
    args = ["train-policy", str(tmp_path / "d.h5"), "--out", str(tmp_path / "run"), "--tracks-ckpt", "a",
            "--upstream", "track_transformer=b"]  # fmt: skip
    assert main(args) == 2
    assert "--tracks-ckpt a and --upstream track_transformer=b disagree" in capsys.readouterr().err
    assert main(["train-policy", "d.h5", "--out", str(tmp_path / "run"), "--upstream", "runs/tt"]) == 2
    assert "expected KIND=PATH" in capsys.readouterr().err


def test_benchmark_refuses_an_unknown_method_naming_the_registered_ones(tmp_path, capsys):
    from anytraj.policies import available_policies

    assert main(["benchmark", "--methods", "nope", "--out", str(tmp_path / "X"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("anytraj benchmark: error:") and "'nope'" in err
    assert all(name in err for name in available_policies())


def test_eval_defaults_to_the_tasks_the_policy_was_trained_on(tmp_path, capsys):
    checkpoint = tmp_path / "policy"
    checkpoint.mkdir()
    config = {"model_type": "no_such_policy", "model_config": {}, "env": {"env_name": "metaworld"},
              "dataset": {"tasks": ["reach", "drawer-open"]}}  # fmt: skip
    (checkpoint / "config.json").write_text(json.dumps(config))
    (checkpoint / "model.safetensors").write_bytes(b"")
    assert main(["eval", str(checkpoint), "--episodes", "1"]) == 2  # the fake checkpoint then fails to load
    captured = capsys.readouterr()
    assert "tasks: the 2 the policy was trained on (reach, drawer-open)" in captured.out
    assert "anytraj eval: error:" in captured.err and "no_such_policy" in captured.err


def test_python_dash_m_runs_the_cli():
    proc = subprocess.run([sys.executable, "-m", "anytraj.cli", "--help"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert "usage: anytraj" in proc.stdout and "train-policy" in proc.stdout


def test_tasks_lists_one_env_when_asked(capsys):
    assert main(["tasks", "--env", "libero"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("env libero:") and "suite libero_goal:" in out and "env metaworld" not in out
    assert "open_the_middle_drawer_of_the_cabinet" in out
    assert main(["tasks", "--env", "nope"]) == 2
    assert "--env 'nope': unknown simulator" in capsys.readouterr().err


def test_a_suite_with_a_customary_budget_sets_the_benchmark_horizon(tiny_dataset):
    """Resolved by the API itself, so that Python and the command line evaluate with the same budget."""
    from anytraj.benchmark.config import benchmark_config

    assert benchmark_config("cpu", env="libero", suite="libero_goal").horizon == 300
    assert benchmark_config("cpu", env="libero", suite="libero_10").horizon == 520
    assert benchmark_config("cpu", env="libero", suite="libero_goal", horizon=50).horizon == 50  # --set wins
    assert benchmark_config("tiny", env="libero", suite="libero_goal").horizon == 5  # the preset sets one
    assert benchmark_config("cpu", suite="mw10").horizon == 200  # Meta-World: the default
    assert benchmark_config("tiny", dataset=tiny_dataset).env == "metaworld"  # a dataset names its simulator


def test_a_missing_libero_install_stops_the_benchmark_before_it_writes(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("LIBERO_ASSETS", str(tmp_path / "no_assets"))
    out = tmp_path / "run"
    assert main(["benchmark", "--env", "libero", "--suite", "libero_goal", "--out", str(out)]) == 2
    assert "LIBERO" in capsys.readouterr().err and not out.exists()


def test_sigterm_stops_a_background_training_like_ctrl_c(tiny_dataset, tiny_tracks, tmp_path):
    """A run started with `nohup ... &` ignores SIGINT; `kill PID` must still leave a resume point."""
    import signal
    import time

    out = tmp_path / "run"
    command = [sys.executable, "-m", "anytraj.cli", "train-tracks", tiny_dataset, "--out", str(out),
               "--max-steps", "100000", "--batch-size", "2", "--set", "dim=32", "--set", "depth=1",
               "--set", "heads=2", "--no-tensorboard", "--precision", "fp32"]  # fmt: skip
    proc = subprocess.Popen(command, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))  # fmt: skip
    try:
        deadline = time.monotonic() + 240
        while not (out / "metrics.jsonl").is_file() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.2)  # the first logged step: the loop is running
        assert proc.poll() is None, proc.stderr.read()
        proc.send_signal(signal.SIGINT)  # ignored, as in a background job
        time.sleep(0.5)
        assert proc.poll() is None
        proc.terminate()
        _, err = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode == 130, err
    assert "interrupted; run the same command again to resume" in err and "Traceback" not in err
    assert (out / "resume" / "training_state.pt").is_file(), err


@pytest.mark.skipif(__import__("torch").cuda.is_available(), reason="this machine has a CUDA device")
def test_benchmark_on_cuda_without_one_fails_before_it_writes(tiny_dataset, tmp_path, capsys):
    out = tmp_path / "run"
    argv = ["benchmark", "--preset", "tiny", "--dataset", tiny_dataset, "--methods", "bc", "--out", str(out),
            "--device", "cuda"]  # fmt: skip
    assert main(argv) == 2
    assert "device 'cuda': torch sees no CUDA device on this machine" in capsys.readouterr().err
    assert not out.exists()
    assert main(["cross-embodiment", "--out", str(out), "--device", "cuda"]) == 2  # before any collection
    assert "device 'cuda'" in capsys.readouterr().err and not out.exists()
