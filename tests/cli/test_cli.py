"""The `pointweave` console script as a user meets it."""

from __future__ import annotations

import subprocess
import sys

from pipelines.cli import COMMANDS, main


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pipelines.cli", *args], capture_output=True, text=True,
                          timeout=120)


def test_help_lists_every_subcommand():
    result = _run("--help")
    assert result.returncode == 0
    for name in COMMANDS:
        assert name in result.stdout
    assert "info" in COMMANDS


def test_info_reports_versions_and_devices():
    result = _run("info")
    assert result.returncode == 0, result.stderr
    assert "torch" in result.stdout and "2.13.0" in result.stdout
    assert "devices" in result.stdout and "cpu" in result.stdout


def test_unknown_command_fails(capsys):
    try:
        main(["no-such-command"])
    except SystemExit as exit_:
        assert exit_.code != 0
    else:  # pragma: no cover - argparse always exits here
        raise AssertionError("argparse accepted an unknown command")
