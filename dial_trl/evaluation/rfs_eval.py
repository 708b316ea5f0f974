"""Evaluate a flow policy on the RFS pool with the standard WOD-E2E RFS (DIAL §4.1 protocol).

Deployment decoding (DIAL §3.1): the classifier predicts the intent, the ODE with CFG decodes one trajectory. The
ordinary-SFT baseline decodes unconditionally (NULL intent, no guidance). Reported per split (held-out = the 100 of
the hash split, rl_train = the other 338, full = all 438): RFS frame mean, trust-region rate, classifier accuracy
against the logged future's intent, and a quick best-of-8 ceiling: one ODE decode per intent (for the baseline,
eight random-noise decodes) and the best standard RFS among them.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDict

from dial_trl import keys
from dial_trl.intents import NULL_INTENT, NUM_INTENTS
from dial_trl.policy.deployment import deploy, ode_decode
from dial_trl.policy.model import FlowPolicy
from dial_trl.rewards.rfs import rater_feedback_score


def _score(pool: TensorDict, traj: torch.Tensor):
    return rater_feedback_score(
        traj, pool[keys.RATER_TRAJECTORIES], pool[keys.RATER_SCORES], pool[keys.INIT_SPEED].reshape(-1)
    )


@torch.no_grad()
def evaluate_on_pool(
    policy: FlowPolicy,
    pool: TensorDict,
    held_out: torch.Tensor,
    *,
    cfg_weight: float = 1.5,
    num_steps: int = 10,
    unconditional: bool = False,
    best_of: bool = True,
    seed: int = 0,
    adherence_weights: Sequence[float] = (),
) -> dict[str, float]:
    """Standard-RFS metrics of the deployment policy on ``pool`` [N]; ``held_out`` [N] bool marks the held split.
    With ``adherence_weights`` (and an intent model) the intent adherence of the held-out frames at those CFG
    weights is added (``adherence/w<w>/...``, :mod:`dial_trl.evaluation.adherence`).

    Keys: ``rfs/{held_out,rl_train,full}``, ``tr/{held_out,full}`` (%), ``intent/accuracy``,
    ``rfs/best_of_8_{held_out,full}``.
    """
    dep = deploy(policy, pool, cfg_weight=cfg_weight, num_steps=num_steps, unconditional=unconditional)
    traj, predicted = dep.trajectory, dep.logits.argmax(-1)
    res = _score(pool, traj)
    score, inside = res.score.double(), res.inside.double()
    held = held_out.bool()
    out = {
        "rfs/held_out": float(score[held].mean()) if held.any() else float("nan"),
        "rfs/rl_train": float(score[~held].mean()) if (~held).any() else float("nan"),
        "rfs/full": float(score.mean()),
        "tr/held_out": 100 * float(inside[held].mean()) if held.any() else float("nan"),
        "tr/full": 100 * float(inside.mean()),
        "intent/accuracy": float((predicted == pool[keys.INTENT].reshape(-1)).double().mean()),
    }
    if best_of:
        n = pool.batch_size[0]
        if unconditional:
            g = torch.Generator().manual_seed(seed)
            noise = torch.randn(n, NUM_INTENTS, keys.FUTURE_STEPS, 2, generator=g)
            null = torch.full((n, NUM_INTENTS), NULL_INTENT)
            props = ode_decode(policy, pool, null, cfg_weight=1.0, num_steps=num_steps, noise=noise)
        else:
            every = torch.arange(NUM_INTENTS).expand(n, -1)
            props = ode_decode(policy, pool, every, cfg_weight=cfg_weight, num_steps=num_steps)
        best = _score(pool, props).score.double().amax(-1)
        out["rfs/best_of_8_held_out"] = float(best[held].mean()) if held.any() else float("nan")
        out["rfs/best_of_8_full"] = float(best.mean())
    if adherence_weights and not unconditional:
        from dial_trl.evaluation.adherence import adherence_metrics, intent_adherence

        res = intent_adherence(policy, pool[held], cfg_weights=adherence_weights, num_steps=num_steps)
        out.update(adherence_metrics(res))
    return out
