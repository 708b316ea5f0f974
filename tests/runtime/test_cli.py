"""The one entry point of every recipe and tool (dial_trl/runtime/cli.py)."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

from dial_trl.runtime.cli import EXIT_ERROR, one_line, run_cli

ROOT = Path(__file__).resolve().parents[2]


def test_a_bad_flag_of_a_tool_is_one_line():
    """argparse printed a tool's whole usage block (seven lines for tools/build_dataset.py) before the error."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    done = subprocess.run(
        [sys.executable, "tools/build_dataset.py", "--preset", "nope"],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
    )
    lines = [line for line in done.stderr.splitlines() if line.strip()]
    assert done.returncode == EXIT_ERROR and len(lines) == 1, done.stderr
    assert "invalid choice: 'nope'" in lines[0] and "--help" in lines[0]


def test_expected_failures_are_one_line_and_interrupts_exit_130(capsys):
    def fails():
        raise ValueError("first line\nsecond line")

    with pytest.raises(SystemExit) as done:
        run_cli(fails, "tool")
    assert done.value.code == EXIT_ERROR
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "first line" in err
    assert "\n" not in one_line(ValueError("a\nb"))

    def interrupted():
        raise KeyboardInterrupt

    with pytest.raises(SystemExit) as done:
        run_cli(interrupted, "tool")
    assert done.value.code == 130
