"""What a finished training run's ``metrics.jsonl`` and ``machines.jsonl`` say: its evaluations, the step-0 and
peak held-out evaluation (the checkpoint-selection rule of DIAL §4.2), seed-mean curves and logged wall time."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from dial_trl.runtime.machine import MACHINES, describe_machine

#: The metric every selection and curve is read from: standard RFS on the held-out pool split.
HELD_OUT = "eval/rfs/held_out"

Rows = list[dict[str, Any]]


def eval_rows(rows: Rows) -> Rows:
    """The rows that hold a held-out evaluation, in logged order."""
    return [r for r in rows if HELD_OUT in r]


def peak(rows: Rows) -> dict[str, dict[str, Any]]:
    """``{"init": first evaluation, "peak": the evaluation with the highest held-out RFS}``."""
    evals = eval_rows(rows)
    return {"init": evals[0], "peak": max(evals, key=lambda r: r[HELD_OUT])}


def last_eval(rows: Rows) -> dict[str, Any]:
    return eval_rows(rows)[-1]


def seed_mean_curve(rows_list: Sequence[Rows], metric: str) -> tuple[list[int], list[float]]:
    """``metric`` against iteration, averaged over seeds at the iterations every seed evaluated."""
    per_seed = [{r["step"]: r[metric] for r in eval_rows(rows)} for rows in rows_list]
    steps = sorted(set.intersection(*[set(p) for p in per_seed]))
    return steps, [sum(p[t] for p in per_seed) / len(per_seed) for t in steps]


def training_seconds(rows: Rows) -> float:
    """Logged wall time of a run; ``time_s`` restarts at 0 in each resumed process, so segments are summed."""
    total, last = 0.0, 0.0
    for r in rows:
        t = r.get("time_s", last)
        if t < last:
            total += last
        last = t
    return total + last


def training_machines(run_dirs: Sequence[Path]) -> dict[str, int]:
    """How many run segments (starts and resumes) ran on each machine, from the runs' ``machines.jsonl``."""
    counts: dict[str, int] = {}
    for d in run_dirs:
        path = Path(d) / MACHINES
        lines = path.read_text().splitlines() if path.exists() else []
        for m in [describe_machine(json.loads(line)) for line in lines] or ["a machine it did not record"]:
            counts[m] = counts.get(m, 0) + 1
    return counts
