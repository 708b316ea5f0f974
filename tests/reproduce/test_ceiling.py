"""The proposal ceiling (dial_trl/reproduce/ceiling.py, DIAL Figure 3): its K grid, the tasks behind each curve,
the curve means and the files it writes, on per-scene values written by hand."""

import json
import math
from pathlib import Path

import torch

from dial_trl.reproduce.ceiling import CURVE_LABELS, K_GRID, ceiling_tasks, curve_means, k_values, write_ceiling_outputs


def test_the_k_grid_stops_at_the_proposal_budget():
    assert K_GRID[-1] == 128  # DIAL §4.2's best-of-128
    assert k_values(16) == [1, 2, 4, 8, 16] and k_values(20) == [1, 2, 4, 8, 16]


def test_each_curve_is_a_cached_proposal_task_of_the_right_model():
    tasks = ceiling_tasks(Path("intent.pt"), Path("ordinary.pt"), 16, {"num_steps": 2}, none_ckpt=Path("none.pt"))
    assert tasks["uncond"].ckpt == Path("ordinary.pt") and tasks["grpo_none"].ckpt == Path("none.pt")
    assert tasks["pooled"].what == "proposals-pooled" and tasks["random"].what == "proposals-random"
    assert {t.settings["n"] for t in tasks.values()} == {16}
    assert set(tasks) == {"uncond", "gt", "predicted", "top_rater", "random", "pooled", "grpo_none"}


def test_curve_means_and_the_written_files(tmp_path):
    per_scene = {
        "uncond": {1: torch.tensor([6.0, 8.0]), 8: torch.tensor([7.0, 9.0])},
        "pooled": {1: None, 8: torch.tensor([8.0, 9.5])},  # no equal-budget point at K = 1
    }
    means = curve_means(per_scene)
    assert means["uncond"] == {1: 7.0, 8: 8.0} and math.isnan(means["pooled"][1]) and means["pooled"][8] == 8.75
    write_ceiling_outputs(per_scene, torch.tensor([7.0, 8.0]), [1, 8], tmp_path)
    out = json.loads((tmp_path / "best_of_k.json").read_text())
    pooled = CURVE_LABELS["pooled"]
    assert out["logged_rfs"] == 7.5 and out["curves"][CURVE_LABELS["uncond"]] == {"1": 7.0, "8": 8.0}
    # pooled − logged at K = 8, scene by scene (1.0, 1.5): mean 1.25, sample sd √0.125, standard error √0.125 / √2
    margin = out["margin_vs_logged"][pooled]["8"]
    assert margin["mean"] == 1.25 and abs(margin["stderr"] - 0.25) < 1e-12
    assert "1" not in out["margin_vs_logged"][pooled]
    csv = (tmp_path / "best_of_k.csv").read_text().splitlines()
    assert csv[0] == "curve,K=1,K=8" and csv[1] == f"{CURVE_LABELS['uncond']},7.0000,8.0000"
    assert (tmp_path / "best_of_k.png").stat().st_size > 0 and (tmp_path / "best_of_k_margin.png").stat().st_size > 0
