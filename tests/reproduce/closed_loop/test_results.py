"""A closed-loop run on disk (dial_trl/reproduce/closed_loop/results.py): episodes read back past a torn line,
table cells, a checkpoint policy named by its bytes, and reruns that refuse other settings."""

import hashlib
import json
import math

import pytest

from dial_trl.reproduce.closed_loop.policies import PolicySpec
from dial_trl.reproduce.closed_loop.results import (
    EPISODES_FILE,
    SETTINGS_FILE,
    ClosedLoopRunError,
    cell,
    policy_settings,
    read_episodes,
    run_closed_loop,
)


def test_episodes_read_back_past_a_torn_last_line(tmp_path):
    rows = [{"scenario": "merge", "seed": 1, "collision": 0.0}, {"scenario": "merge", "seed": 2, "plan_rfs": None}]
    text = "".join(json.dumps(r) + "\n" for r in rows) + '{"scenario": "merge", "se'  # a kill mid-write
    (tmp_path / EPISODES_FILE).write_text(text)
    got = read_episodes(tmp_path)
    assert [r["seed"] for r in got] == [1, 2] and math.isnan(got[1]["plan_rfs"])  # None (JSON) is NaN again
    assert read_episodes(tmp_path / "nothing") == []


def test_cells_by_hand():
    assert cell({"mean": 0.25, "se": 0.05}, 100.0, 1) == "25.0 ± 5.0"
    assert cell({"mean": 0.25, "se": math.nan}, 100.0, 1) == "25.0"  # one episode: no standard error
    assert cell({"mean": math.nan, "se": math.nan}, 1.0, 2) == "–"


def test_a_checkpoint_policy_is_named_by_its_bytes(tmp_path):
    ckpt = tmp_path / "last.pt"
    ckpt.write_bytes(b"weights v1")
    s = policy_settings(PolicySpec("checkpoint", checkpoint=str(ckpt)))
    assert s["checkpoint_sha256"] == hashlib.sha256(b"weights v1").hexdigest() and s["kind"] == "checkpoint"
    assert "checkpoint_sha256" not in policy_settings(PolicySpec("stand_still"))


def test_a_rerun_with_other_settings_is_refused_naming_them(tmp_path):
    out = tmp_path / "cl"
    policy = PolicySpec("stand_still")
    summary = run_closed_loop(policy, [], out, settings={"episodes": 0, "decode": "ode"}, progress=False)
    assert summary["episodes"] == 0 and json.loads((out / SETTINGS_FILE).read_text())["decode"] == "ode"
    with pytest.raises(ClosedLoopRunError, match=r"other settings \(decode\)"):
        run_closed_loop(policy, [], out, settings={"episodes": 0, "decode": "sde"}, progress=False)
    run_closed_loop(policy, [], out, settings={"episodes": 0, "decode": "sde"}, overwrite=True, progress=False)
    assert json.loads((out / SETTINGS_FILE).read_text())["decode"] == "sde"
    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    with pytest.raises(ClosedLoopRunError, match="is not a closed-loop run"):
        run_closed_loop(policy, [], foreign, settings={}, progress=False)
