"""Model-independent properties of a built benchmark, measured from the written datasets (the targets its dataset
card, datasets/highway_e2e/README.md, states).

They are read back through :func:`dial_trl.data.load_frames`, so measuring them also round-trips the data.

- ``logged_rfs``: standard RFS of the logged future over the pool (WOD-E2E reports 8.13 for its logs);
- ``logged_trust_region_rate``: % of pool frames whose logged future is inside a rater's trust region;
- ``rater_intent_span_2plus``: fraction of pool frames whose three rater trajectories span >= 2 intents;
- ``top_rater_intent_differs``: fraction whose top-rated trajectory's intent differs from the logged one's;
- ``train_intent_histogram``: fraction of training frames per intent (NULL excluded);
- ``another_maneuver_preferred`` (DIAL's premise P1, :mod:`dial_trl.evaluation.premise`): fraction of pool
  frames (all, held-out, and per scenario) where raters score another maneuver ≥ 2 m away ≥ 2 points above
  the logged one; ``logged_rfs_by_scenario`` is P2 per scenario;
- ``events``: for long-tail builds, per rare-event scenario the pool sequences whose event happened.
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import torch

from dial_trl import keys
from dial_trl.data import load_frames
from dial_trl.intents import another_maneuver_preferred, intent_histogram, rater_intents
from dial_trl.rewards.rfs import rater_feedback_score, summarize_rfs
from dial_trl.splits import held_out_count, split_pool


def measure_properties(root: str | Path, num_test: int = 0) -> dict:
    """The measured properties of a build (module doc); ``num_test``: its test split's sequences
    (``BuildConfig.pool_test_sequences``), which add ``pool_split['test']`` and P1 on that split."""
    root = Path(root)
    train = load_frames(root / "train", image_keys=())
    pool = load_frames(root / "rfs_pool", image_keys=())
    p = pool.frames
    v0 = p[keys.INIT_SPEED].reshape(-1)
    res = rater_feedback_score(
        p[keys.ACTION].double(), p[keys.RATER_TRAJECTORIES].double(), p[keys.RATER_SCORES].double(), v0.double()
    )
    summary = summarize_rfs(res.score, res.inside)
    n = p.batch_size[0]
    per_rater = rater_intents(p[keys.RATER_TRAJECTORIES], v0)
    span = torch.tensor([len(set(r.tolist())) >= 2 for r in per_rater], dtype=torch.float64)
    top = p[keys.RATER_SCORES].argmax(-1)
    top_intent = per_rater.gather(1, top[:, None]).squeeze(1)
    differs = (top_intent != p[keys.INTENT].reshape(-1)).double()
    parts = split_pool(pool.sequence_ids, num_held_out=held_out_count(n), num_test=num_test)
    rl, held = parts["rl_train"], parts["held_out"]
    scores = p[keys.RATER_SCORES].sort(dim=-1, descending=True).values
    p1 = another_maneuver_preferred(
        p[keys.RATER_TRAJECTORIES], p[keys.RATER_SCORES], p[keys.ACTION], res.score, p[keys.INTENT], init_speed=v0
    ).double()
    held_ids = set(held)
    held_mask = torch.tensor([s in held_ids for s in pool.sequence_ids])
    test_ids = set(parts["test"])
    test_mask = torch.tensor([s in test_ids for s in pool.sequence_ids])
    by_scenario: dict[str, list[int]] = {}
    for i, s in enumerate(pool.scenarios):
        by_scenario.setdefault(s, []).append(i)
    return {
        "num_train_sequences": len(train.sequence_ids),
        "num_train_frames": int(train.frames.batch_size[0]),
        "num_pool_frames": int(n),
        "pool_split": {"rl_train": len(rl), "held_out": len(held), **({"test": len(test_ids)} if num_test else {})},
        "logged_rfs": round(summary["rfs"], 4),
        "logged_trust_region_rate": round(summary["trust_region_rate"], 2),
        "rater_intent_span_2plus": round(float(span.mean()), 4),
        "top_rater_intent_differs": round(float(differs.mean()), 4),
        "rater_score_mean_by_rank": [round(float(x), 3) for x in scores.mean(0)],
        "train_intent_histogram": {k: round(v, 4) for k, v in intent_histogram(train.frames[keys.INTENT]).items()},
        "pool_intent_histogram": {k: round(v, 4) for k, v in intent_histogram(p[keys.INTENT]).items()},
        "train_scenarios": dict(Counter(train.scenarios)),
        "pool_scenarios": dict(Counter(pool.scenarios)),
        "another_maneuver_preferred": round(float(p1.mean()), 4),
        "another_maneuver_preferred_held_out": round(float(p1[held_mask].mean()), 4) if held_mask.any() else None,
        **(
            {"another_maneuver_preferred_test": round(float(p1[test_mask].mean()), 4)}
            if num_test and test_mask.any()
            else {}
        ),
        "another_maneuver_preferred_by_scenario": {
            s: round(float(p1[idx].mean()), 4) for s, idx in sorted(by_scenario.items())
        },
        "logged_rfs_by_scenario": {s: round(float(res.score[idx].mean()), 4) for s, idx in sorted(by_scenario.items())},
    }
