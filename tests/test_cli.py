"""CLI smoke tests: help lists the sub-commands; known errors are one line and exit 2."""

from __future__ import annotations

import subprocess
import sys

from eval.cli import main


def test_help_lists_subcommands(capsys):
    assert main(["--help"]) == 0
    assert "validate" in capsys.readouterr().out


def test_console_script_runs():
    out = subprocess.run([sys.executable, "-m", "eval.cli", "--help"], capture_output=True, text=True)
    assert out.returncode == 0 and "validate" in out.stdout


def test_unknown_command_is_a_usage_error():
    assert main(["no-such-command"]) == 2
