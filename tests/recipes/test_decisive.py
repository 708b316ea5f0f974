"""recipes/decisive.py end to end on the smoke three-split build: records, the pilot's decision, the comparison."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_the_pilot_and_the_comparison_write_a_record_per_run(tmp_path):
    from dial_trl.benchmark.build import PRESETS, build_benchmark
    from dial_trl.reproduce.experiment import ARMS, end_gain
    from dial_trl.reproduce.records import check_parents, read_records

    data = build_benchmark(tmp_path / "data", PRESETS["smoke-longtail-3split"], workers=2)
    common = ["--jobs", "1", "--data", str(data), "--dataset_preset", "smoke-longtail-3split"]
    common += ["--runs_root", str(tmp_path / "runs"), "--out", str(tmp_path / "out")]
    common += ["--sft_preset", "smoke", "--grpo_preset", "smoke", "--iterations", "2"]
    common += ["--pilot_lrs", "[1e-4]", "--pilot_rewards", "[main, A]"]
    for stage in ("pilot", "compare"):
        subprocess.run(
            [sys.executable, str(ROOT / "recipes" / "decisive.py"), "--stage", stage, *common], check=True, cwd=ROOT
        )
    records = read_records(tmp_path / "out" / "records")
    check_parents(records)
    by_name = {r["name"]: r for r in records.values()}
    assert set(by_name) == {
        "sft-intent-s0",
        "sft-ordinary-s0",
        "pilot-none-intent-lr0.0001-main-w1",
        "pilot-none-intent-lr0.0001-A-w1",
        "pilot-multi-lr0.0001-main-w1",
        "pilot-multi-lr0.0001-main-w1.5",
        *(f"{arm}-s0" for arm in ARMS),
    }
    pilot = by_name["pilot-none-intent-lr0.0001-A-w1"]
    assert set(pilot["decodes"]["last"]) == {"held_out"}  # the pilot never reads the test split
    assert all(v is None for v in pilot["curves"]["rfs/test"])
    assert "--reward.variant" in pilot["command"] and pilot["setting"]["reward"] == "A"
    decision = json.loads((tmp_path / "out" / "pilot_decision.json").read_text())
    gains = decision["stage_a"]["gains"]
    assert gains["pilot-none-intent-lr0.0001-A-w1"] == pytest.approx(end_gain(pilot, by_name["sft-intent-s0"], "null"))
    multi = by_name["multi-s0"]
    assert set(multi["decodes"]["selected"]["test"]) >= {"classifier", "null", "oracle", "refit"}
    assert len(multi["decodes"]["last"]["test"]["classifier"]) == 3  # the smoke build's three test sequences
    assert None not in multi["curves"]["rfs/test"]
    assert by_name["none-s0"]["parent"]["name"] == "sft-ordinary-s0"
    assert set(by_name["sft-ordinary-s0"]["decodes"]["last"]["test"]) == {"null"}
