"""What a run's metrics.jsonl and machines.jsonl say (dial_trl/reproduce/run_metrics.py), read by hand."""

import json

from dial_trl.reproduce.run_metrics import (
    last_eval,
    peak,
    seed_mean_curve,
    training_machines,
    training_seconds,
)

ROWS = [
    {"step": 0, "eval/rfs/held_out": 6.0, "time_s": 1.0},
    {"step": 1, "train/reward": 0.1, "time_s": 5.0},
    {"step": 20, "eval/rfs/held_out": 6.5, "time_s": 30.0},
    {"step": 40, "eval/rfs/held_out": 6.25, "time_s": 12.0},  # a resumed process: time_s restarted
]


def test_peak_last_and_seed_means_by_hand():
    assert peak(ROWS)["init"]["step"] == 0 and peak(ROWS)["peak"]["step"] == 20
    assert last_eval(ROWS)["step"] == 40
    other = [{"step": 0, "eval/rfs/held_out": 7.0}, {"step": 20, "eval/rfs/held_out": 7.5}]
    # iterations both seeds evaluated: 0 and 20; means (6.0 + 7.0) / 2 and (6.5 + 7.5) / 2
    assert seed_mean_curve([ROWS, other], "eval/rfs/held_out") == ([0, 20], [6.5, 7.0])


def test_wall_time_sums_resumed_segments_and_machines_are_counted(tmp_path):
    assert training_seconds(ROWS) == 30.0 + 12.0  # the first segment ended at 30 s, the second ran 12 s
    run = tmp_path / "run"
    run.mkdir()
    seg = {"cpu": "CPU X", "cpu_capability": "AVX2", "threads": 1, "torch": "2.15.0"}
    (run / "machines.jsonl").write_text(json.dumps(seg) + "\n" + json.dumps({**seg, "threads": 2}) + "\n")
    counts = training_machines([run, tmp_path / "unrecorded"])
    assert counts == {
        "CPU X (AVX2, 1 threads), torch 2.15.0": 1,
        "CPU X (AVX2, 2 threads), torch 2.15.0": 1,
        "a machine it did not record": 1,
    }
