"""The report's closed-loop section (dial_trl/reproduce/closed_loop_report.py): rows pooled over seeds, the
open-loop RFS of a training run read from its metrics, and the RFS-driving correlations, by hand."""

import json
import math

import numpy as np
import pytest


def test_report_rows_pool_seeds_and_correlation_by_hand(tmp_path):
    from dial_trl.reproduce.closed_loop_report import (
        ClosedLoopEntry,
        pearson,
        plot_rfs_vs_driving,
        rfs_driving_correlations,
        table_rows,
    )

    def eps(collisions, progress):
        return [{"scenario": "a", "collision": c, "progress_m": p} for c, p in zip(collisions, progress, strict=True)]

    a = ClosedLoopEntry("multi s0", eps([1.0, 0.0], [10.0, 20.0]), 7.0)
    b = ClosedLoopEntry("multi s1", eps([0.0, 0.0], [30.0, 40.0]), 8.0)
    c = ClosedLoopEntry("sft", eps([1.0, 1.0], [5.0, 5.0]), 6.0, failed=1)
    rows = table_rows({"multi": [a, b], "sft": [c]})
    assert rows[0][:3] == ["multi", "4", "25.0 ± 25.0"]  # pooled over seeds: 1 of 4 collided, se = 0.5/sqrt(4)
    assert rows[1][:2] == ["sft", "2 (+1 failed)"]
    # x = 7, 8, 6; collision % = 50, 0, 100 -> exactly anti-correlated; progress 15, 35, 5 -> r by hand
    r = rfs_driving_correlations([a, b, c])
    assert r["collision"] == pytest.approx(-1.0)
    x, y = np.array([7.0, 8.0, 6.0]), np.array([15.0, 35.0, 5.0])
    by_hand = ((x - x.mean()) * (y - y.mean())).sum() / np.sqrt(
        ((x - x.mean()) ** 2).sum() * ((y - y.mean()) ** 2).sum()
    )
    assert r["progress_m"] == pytest.approx(by_hand) and math.isnan(pearson([1.0, 2.0], [3.0, 4.0]))
    assert plot_rfs_vs_driving([a, b, c], tmp_path / "s.png") == r and (tmp_path / "s.png").stat().st_size > 1000


def test_the_open_loop_rfs_is_the_runs_last_held_out_evaluation(tmp_path):
    from dial_trl.reproduce.closed_loop_report import final_held_out_rfs
    from dial_trl.reproduce.run_metrics import HELD_OUT

    assert final_held_out_rfs(tmp_path) is None  # no metrics.jsonl
    rows = [{"step": 0, HELD_OUT: 6.5}, {"step": 5, "train/loss": 1.0}, {"step": 10, HELD_OUT: 7.25}]
    (tmp_path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    assert final_held_out_rfs(tmp_path) == 7.25
