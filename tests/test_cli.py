"""CLI surface: help for every command, clear errors, stubs that do not pretend."""

import subprocess
import sys

import pytest

from reflectdepth.cli import build_parser, main

COMMANDS = ["synth", "train-seg", "train-depth", "predict", "evaluate", "bench", "demo"]


def test_top_level_help_lists_commands(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    for name in COMMANDS:
        assert name in out


@pytest.mark.parametrize("name", COMMANDS)
def test_every_command_has_help(name, capsys):
    with pytest.raises(SystemExit) as exc:
        main([name, "--help"])
    assert exc.value.code == 0
    assert "usage" in capsys.readouterr().out


def test_console_entry_point_runs():
    proc = subprocess.run(
        [sys.executable, "-m", "reflectdepth", "--version"], capture_output=True, text=True
    )
    assert proc.returncode == 0
    assert "reflectdepth" in proc.stdout


def test_parser_rejects_bad_size():
    with pytest.raises(SystemExit):
        build_parser().parse_args(["synth", "x", "--num", "1", "--size", "12by4"])
