"""Proposal sets and diversity metrics (DIAL §4.3 Figure 3, §4.5 Table 3).

- :func:`strategy_proposals`: N trajectories per scene under a per-sample intent strategy (``gt``, ``predicted``,
  ``top_rater``, ``random``), pooled over all eight intents (``pooled``: N/8 per intent), or from ordinary SFT
  sampling (``unconditional``: NULL intent, no guidance). Each is an ODE decode from fresh Gaussian noise.
- :func:`diversity_metrics`: D1 = mean pairwise ADE over the 8 intent-conditional trajectories of a scene (CFG
  off, zero noise), D2 = the per-scene std of their standard RFS, D3@1 / D3@16 = expected best-of-1 / best-of-16
  standard RFS of 16 intent-conditioned proposals (8 intents × 2 noise draws, CFG off), gap = D3@16 − D3@1.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict

from dial_trl import keys
from dial_trl.evaluation.best_of_k import expected_best_of_k
from dial_trl.flow_time import NUM_STEPS
from dial_trl.intents import NULL_INTENT, NUM_INTENTS, logged_and_top_rater_intents
from dial_trl.policy.deployment import intent_logits, ode_decode
from dial_trl.policy.guidance import DEPLOYMENT_WEIGHT
from dial_trl.policy.model import FlowPolicy
from dial_trl.rewards.rfs import rater_feedback_score

PROPOSAL_STRATEGIES = ("unconditional", "gt", "predicted", "top_rater", "random", "pooled")


def scene_intents(policy: FlowPolicy, pool: TensorDict) -> dict[str, torch.Tensor]:
    """Per-scene intents [F] for the single-intent strategies: ``gt`` and ``top_rater``
    (:func:`dial_trl.intents.logged_and_top_rater_intents`) and ``predicted`` (the deployment classifier)."""
    gt, top = logged_and_top_rater_intents(
        pool[keys.ACTION], pool[keys.RATER_TRAJECTORIES], pool[keys.RATER_SCORES], pool[keys.INIT_SPEED]
    )
    return {"gt": gt, "top_rater": top, "predicted": intent_logits(policy, pool).argmax(-1)}


def strategy_proposals(
    policy: FlowPolicy,
    pool: TensorDict,
    strategy: str,
    n: int,
    *,
    cfg_weight: float = DEPLOYMENT_WEIGHT,
    num_steps: int = NUM_STEPS,
    seed: int = 0,
) -> torch.Tensor:
    """Trajectories [F, N, 20, 2] for ``strategy`` (see module doc); ``pooled`` orders them intent-major."""
    if strategy not in PROPOSAL_STRATEGIES:
        raise ValueError(f"strategy must be one of {PROPOSAL_STRATEGIES}, got {strategy!r}")
    f = pool.batch_size[0]
    g = torch.Generator().manual_seed(seed)
    noise = torch.randn(f, n, keys.FUTURE_STEPS, 2, generator=g)
    w = cfg_weight
    if strategy == "unconditional":
        intents, w = torch.full((f, n), NULL_INTENT), 1.0
    elif strategy == "random":
        intents = torch.randint(0, NUM_INTENTS, (f, n), generator=g)
    elif strategy == "pooled":
        if n % NUM_INTENTS:
            raise ValueError(f"pooled proposals need N divisible by {NUM_INTENTS}")
        intents = torch.arange(NUM_INTENTS).repeat_interleave(n // NUM_INTENTS).expand(f, n)
    else:
        intents = scene_intents(policy, pool)[strategy][:, None].expand(f, n)
    return ode_decode(policy, pool, intents.contiguous(), cfg_weight=w, num_steps=num_steps, noise=noise)


def score_proposals(pool: TensorDict, proposals: torch.Tensor) -> torch.Tensor:
    """Standard RFS [F, N] of proposals [F, N, 20, 2]."""
    return rater_feedback_score(
        proposals, pool[keys.RATER_TRAJECTORIES], pool[keys.RATER_SCORES], pool[keys.INIT_SPEED].reshape(-1)
    ).score


def diversity_metrics(
    policy: FlowPolicy, pool: TensorDict, num_steps: int = NUM_STEPS, seed: int = 0, *, unconditional: bool = False
) -> dict[str, float]:
    """D1, D2, D3@1, D3@16 and the gap (Table 3) on ``pool`` (usually the held-out split), CFG off.

    D1: mean pairwise ADE (m) of the eight per-intent zero-noise decodes; D2: the spread (std) of their standard
    RFS; D3@K: expected best-of-K RFS of 16 noisy decodes, two per intent. ``unconditional`` (a model trained
    without intents, e.g. ordinary SFT or the ``none`` control): the eight decodes are NULL-intent decodes from
    eight noise draws, and the 16 proposals NULL-intent decodes from 16 — the same budget, diversity from noise
    alone.
    """
    f = pool.batch_size[0]
    g = torch.Generator().manual_seed(seed)
    if unconditional:
        null8 = torch.full((f, NUM_INTENTS), NULL_INTENT)
        eight_noise = torch.randn(f, NUM_INTENTS, keys.FUTURE_STEPS, 2, generator=g)
        per_intent = ode_decode(policy, pool, null8, cfg_weight=1.0, num_steps=num_steps, noise=eight_noise)
    else:
        every = torch.arange(NUM_INTENTS).expand(f, -1).contiguous()
        per_intent = ode_decode(policy, pool, every, cfg_weight=1.0, num_steps=num_steps)
    pair_ade = (per_intent[:, :, None] - per_intent[:, None, :]).norm(dim=-1).mean(-1)  # [F, 8, 8]
    iu = torch.triu_indices(NUM_INTENTS, NUM_INTENTS, offset=1)
    d1 = pair_ade[:, iu[0], iu[1]].mean()
    d2 = score_proposals(pool, per_intent).double().std(dim=-1, unbiased=False).mean()
    noise = torch.randn(f, 16, keys.FUTURE_STEPS, 2, generator=g)
    if unconditional:
        two_each = torch.full((f, 16), NULL_INTENT)
    else:
        two_each = torch.arange(NUM_INTENTS).repeat_interleave(2).expand(f, -1).contiguous()
    props = ode_decode(policy, pool, two_each, cfg_weight=1.0, num_steps=num_steps, noise=noise)
    scores = score_proposals(pool, props)
    d3_1 = float(expected_best_of_k(scores, 1).mean())
    d3_16 = float(expected_best_of_k(scores, 16).mean())
    return {"D1": float(d1), "D2": float(d2), "D3@1": d3_1, "D3@16": d3_16, "gap": d3_16 - d3_1}
