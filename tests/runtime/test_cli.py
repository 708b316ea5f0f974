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
    assert "--preset 'nope': must be one of" in lines[0] and "--help" in lines[0]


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


#: Every entry point that runs through run_cli, with the name its messages carry.
ENTRY_POINTS = {
    "recipes/closed_loop.py": "closed_loop",
    "recipes/decisive.py": "decisive",
    "recipes/grpo_multi_intent.py": "grpo_multi_intent",
    "recipes/main_job.py": "main_job",
    "recipes/report.py": "report",
    "recipes/sft.py": "sft",
    "tools/adherence.py": "adherence",
    "tools/build_dataset.py": "build_dataset",
    "tools/closed_loop_compare.py": "closed_loop_compare",
    "tools/compare_runs.py": "compare_runs",
    "tools/convert_wod_e2e.py": "convert_wod_e2e",
    "tools/premise.py": "premise",
    "tools/show_frame.py": "show_frame",
    "tools/write_submission.py": "write_submission",
}


def test_the_entry_point_list_is_complete():
    found = {
        f"{p.parent.name}/{p.name}"
        for folder in ("recipes", "tools")
        for p in (ROOT / folder).glob("*.py")
        if "run_cli(main" in p.read_text()
    }
    assert found == set(ENTRY_POINTS)


@pytest.mark.parametrize("script", sorted(ENTRY_POINTS))
def test_ctrl_c_while_torch_imports_is_one_line_and_status_130(script, tmp_path):
    """Ctrl-C in an entry point's first seconds lands in ``import torch`` (or in a module that imports it); a
    stand-in torch package that raises KeyboardInterrupt on import puts it there deterministically. The entry point
    then says ``[name] interrupted`` in one line and exits 130; an entry point whose ``--help`` never imports torch
    exits 0. Either way no traceback."""
    (tmp_path / "torch").mkdir()
    (tmp_path / "torch" / "__init__.py").write_text("raise KeyboardInterrupt\n")
    env = {**os.environ, "PYTHONPATH": f"{tmp_path}{os.pathsep}{ROOT}"}
    env.pop("DIAL_DEBUG", None)
    done = subprocess.run(
        [sys.executable, script, "--help"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=120
    )
    assert "Traceback" not in done.stderr, done.stderr
    if done.returncode == 0:  # its --help is parsed before anything imports torch
        return
    assert done.returncode == 130, done.stderr
    assert done.stderr == f"[{ENTRY_POINTS[script]}] interrupted\n"


def test_ctrl_c_while_torch_imports_keeps_its_traceback_with_debug(tmp_path):
    (tmp_path / "torch").mkdir()
    (tmp_path / "torch" / "__init__.py").write_text("raise KeyboardInterrupt\n")
    env = {**os.environ, "PYTHONPATH": f"{tmp_path}{os.pathsep}{ROOT}", "DIAL_DEBUG": "1"}
    done = subprocess.run(
        [sys.executable, "recipes/sft.py", "--help"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=120
    )
    assert "Traceback" in done.stderr and "KeyboardInterrupt" in done.stderr
