"""Every sub-command has --help, and bad input exits 2 with a message naming the problem."""

from __future__ import annotations

import pytest

from anytraj.cli import build_parser, main

COMMANDS = [
    ["collect"], ["info"], ["tasks"], ["annotate"], ["import-videos"], ["train-tracks"], ["eval-tracks"],
    ["train-policy"], ["eval"], ["viz", "tracks"], ["viz", "predict"],
    ["bench", "collect"], ["bench", "tracking"], ["bench", "tracks"], ["bench", "policy"],
]  # fmt: skip


@pytest.mark.parametrize("command", COMMANDS, ids=" ".join)
def test_every_command_has_help(command, capsys):
    with pytest.raises(SystemExit) as exit_info:
        build_parser().parse_args([*command, "--help"])
    assert exit_info.value.code == 0
    assert "usage: anytraj" in capsys.readouterr().out


def test_bad_input_exits_2_with_a_clear_message(tmp_path, capsys):
    assert main(["info", str(tmp_path / "missing.h5")]) == 2
    assert "missing.h5" in capsys.readouterr().err
    assert main(["collect", "--tasks", "fly", "--out", str(tmp_path / "x.h5")]) == 2
    assert "unknown Meta-World task" in capsys.readouterr().err
    assert not (tmp_path / "x.h5").exists()
