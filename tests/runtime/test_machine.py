"""Where and with what a run segment ran (dial_trl/runtime/machine.py)."""

import json
import subprocess

from dial_trl.runtime.machine import code_version, machine_info, record_machine


def _git(repo, *args):
    subprocess.run(["git", *args], cwd=repo, check=True, capture_output=True)


def test_code_version_names_the_commit_and_a_dirty_tree_but_not_reports_or_figures(tmp_path):
    repo = tmp_path / "repo"
    (repo / "reports").mkdir(parents=True)
    (repo / "docs").mkdir()
    (repo / "code.py").write_text("x = 1\n")
    (repo / "reports" / "r.md").write_text("a\n")
    (repo / "docs" / "pool_frames.png").write_bytes(b"a")
    _git(repo, "init", "-q")
    _git(repo, "-c", "user.email=a@b", "-c", "user.name=a", "add", ".")
    _git(repo, "-c", "user.email=a@b", "-c", "user.name=a", "commit", "-qm", "first")
    head = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], cwd=repo, capture_output=True, text=True, check=True
    ).stdout.strip()
    assert code_version(repo) == head
    (repo / "reports" / "r.md").write_text("b\n")  # a report is an output: still clean
    (repo / "docs" / "pool_frames.png").write_bytes(b"b")  # so is a figure the main job renders into docs/
    (repo / "new.py").write_text("untracked\n")
    assert code_version(repo) == head
    (repo / "code.py").write_text("x = 2\n")
    assert code_version(repo) == head + "+dirty"
    assert code_version(tmp_path / "not-a-repo") == "unknown"


def test_each_segment_records_its_machine_and_code(tmp_path):
    record_machine(tmp_path, resume=False)
    record_machine(tmp_path, resume=True)
    rows = [json.loads(line) for line in (tmp_path / "machines.jsonl").read_text().splitlines()]
    assert [r["resume"] for r in rows] == [False, True]
    assert set(machine_info()) <= set(rows[0]) and "code" in rows[0] and rows[0]["threads"] >= 1
