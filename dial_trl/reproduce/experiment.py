"""The decisive DIAL experiment's rules, read from run records (:mod:`dial_trl.reproduce.records`): each arm's
deployed decode, the end-of-run gains the pilot's rules compare, and the rules themselves — fixed in
reports/notes/2026-12-24-decisive-experiment-plan.md before any run they read.

Nothing here trains or decodes: every function takes records (plain JSON) and returns plain data, so the rules can be
re-applied to committed records on any machine.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

from dial_trl.reproduce.statistics import t_interval

#: The comparison's arms: name -> (--groups.strategy, the SFT model it starts from, its deployed decode). The plain
#: control deploys with NULL (its NULL rollouts train that branch; the plan's addendum says why).
ARMS: dict[str, tuple[str, str, str]] = {
    "multi": ("multi", "intent", "classifier"),  # DIAL's multi-intent CFG GRPO
    "random": ("random", "intent", "classifier"),  # DIAL §4.4's strongest single-intent baseline
    "none-intent": ("none", "intent", "null"),  # the plain control from the same start (not in DIAL)
    "none": ("none", "ordinary", "null"),  # DIAL's plain Flow-GRPO control, from ordinary SFT
}
#: The deployed decode of each SFT model.
SFT_DECODE = {"intent": "classifier", "ordinary": "null"}


def scene_scores(record: Mapping[str, Any], role: str, split: str, decode: str) -> list[float]:
    """Per-scene standard RFS of one checkpoint (``role``: ``last`` or ``selected``; an SFT record has ``last``
    only) on ``split`` under ``decode``; ``KeyError`` naming what the record lacks."""
    try:
        return list(record["decodes"][role][split][decode])
    except (KeyError, TypeError):
        raise KeyError(f"record {record['name']} has no {decode} decode of its {role} checkpoint on {split}") from None


def paired_gain(start: Sequence[float], end: Sequence[float]) -> dict[str, float]:
    """Mean of the per-scene differences ``end − start`` with its standard error and t(n − 1) 95% interval."""
    if len(start) != len(end) or not start:
        raise ValueError(f"paired scores need the same scenes: {len(start)} vs {len(end)}")
    diff = [b - a for a, b in zip(start, end, strict=True)]
    ti = t_interval(diff)
    se = ti["sd"] / math.sqrt(ti["n"]) if ti["n"] > 1 else math.nan
    return {"mean": ti["mean"], "se": se, "low": ti["low"], "high": ti["high"], "n": ti["n"]}


def end_gain(run: Mapping[str, Any], sft: Mapping[str, Any], decode: str, split: str = "held_out") -> dict[str, float]:
    """A GRPO run's end-of-run gain over its SFT start on ``split`` under ``decode`` (the last checkpoint against
    the SFT checkpoint, scene by scene)."""
    if run["parent"]["sha256"] != sft["checkpoints"]["last"]:
        raise ValueError(f"record {run['name']} did not start from {sft['name']} (another checkpoint hash)")
    return paired_gain(scene_scores(sft, "last", split, decode), scene_scores(run, "last", split, decode))


def choose(gains: Mapping[str, Mapping[str, float]], preference: Sequence[str]) -> str:
    """The rule of the pilot: the candidate with the largest mean gain; candidates within one standard error of
    it (the best one's) are tied, and the tie goes to the first of them in ``preference``."""
    if not gains:
        raise ValueError("no candidates")
    missing = set(gains) - set(preference)
    if missing:
        raise ValueError(f"candidates without a place in the preference order: {sorted(missing)}")
    best = max(gains, key=lambda k: gains[k]["mean"])
    margin = gains[best]["se"]
    tied = [k for k in gains if gains[best]["mean"] - gains[k]["mean"] <= margin]
    return min(tied, key=preference.index)


def setting_name(lr: float, reward: str, rollout_cfg: float) -> str:
    """A pilot setting's short name, e.g. ``lr5e-06-main-w1``."""
    return f"lr{lr:g}-{reward}-w{rollout_cfg:g}"


def learns(gain: Mapping[str, float]) -> bool:
    """Whether a gain's t interval lies above 0 (the plan's "the control learns")."""
    return gain["low"] > 0
