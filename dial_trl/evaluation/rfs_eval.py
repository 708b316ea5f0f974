"""Evaluate a flow policy on the RFS pool with the standard WOD-E2E RFS (DIAL §4.1 protocol).

Deployment decoding (DIAL §3.1): the classifier predicts the intent, the ODE with CFG decodes one trajectory. The
ordinary-SFT baseline decodes unconditionally (NULL intent, no guidance). Reported per split (held-out = the 100 of
the hash split, rl_train = the other 338, full = all 438): RFS frame mean, trust-region rate, classifier accuracy
against the logged future's intent, and a quick best-of-8 ceiling: one ODE decode per intent (for the baseline,
eight random-noise decodes) and the best standard RFS among them.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict

from dial_trl import flow_time, keys
from dial_trl.intents import NULL_INTENT, NUM_INTENTS
from dial_trl.policy.model import FlowPolicy
from dial_trl.policy.samplers import sample_chain
from dial_trl.rewards.rfs import rater_feedback_score


@torch.no_grad()
def decode(
    policy: FlowPolicy,
    obs: TensorDict,
    intents: torch.Tensor,
    cfg_weight: float = 1.0,
    num_steps: int = 10,
    noise: torch.Tensor | None = None,
    batch_size: int = 256,
) -> torch.Tensor:
    """ODE-decode trajectories (metres) for scenes ``obs`` [N] under intents [N, K] → [N, K, 20, 2].

    The prefix of each scene is encoded once for its K decodes. ``noise`` [N, K, 20, 2] defaults to zeros (the
    prior's mode: a deterministic decode).
    """
    n, k = intents.shape
    times = flow_time.time_grid(num_steps)
    out = []
    was_training = policy.training
    policy.eval()
    try:
        for s in range(0, n, batch_size):
            e = min(s + batch_size, n)
            prefix = policy.encode({key: obs.get(key)[s:e] for key in policy.observation_keys})
            group = torch.arange(e - s).repeat_interleave(k)
            x0 = (
                torch.zeros((e - s) * k, keys.FUTURE_STEPS, 2)
                if noise is None
                else noise[s:e].reshape(-1, keys.FUTURE_STEPS, 2)
            )
            chain, _ = sample_chain(
                lambda x, t, c, g, p=prefix: policy.velocity(p[g], x, t, c),
                x0,
                intents[s:e].reshape(-1),
                group,
                times,
                "ode",
                0.0,
                cfg_weight,
                NULL_INTENT,
            )
            out.append(policy.normalizer.denormalize_action(chain[:, -1]).reshape(e - s, k, keys.FUTURE_STEPS, 2))
    finally:
        policy.train(was_training)
    return torch.cat(out)


@torch.no_grad()
def deployment_trajectories(
    policy: FlowPolicy,
    obs: TensorDict,
    cfg_weight: float = 1.5,
    num_steps: int = 10,
    unconditional: bool = False,
    batch_size: int = 256,
) -> tuple[torch.Tensor, torch.Tensor]:
    """(trajectories [N, 20, 2], classifier intent [N]) of the deployment policy."""
    n = obs.batch_size[0]
    logits = []
    was_training = policy.training
    policy.eval()
    try:
        for s in range(0, n, batch_size):
            prefix = policy.encode({key: obs.get(key)[s : s + batch_size] for key in policy.observation_keys})
            logits.append(policy.intent_logits(prefix))
    finally:
        policy.train(was_training)
    predicted = torch.cat(logits).argmax(-1)
    if unconditional:
        traj = decode(policy, obs, torch.full((n, 1), NULL_INTENT), 1.0, num_steps, batch_size=batch_size)
    else:
        traj = decode(policy, obs, predicted[:, None], cfg_weight, num_steps, batch_size=batch_size)
    return traj[:, 0], predicted


def _score(pool: TensorDict, traj: torch.Tensor):
    return rater_feedback_score(
        traj, pool[keys.RATER_TRAJECTORIES], pool[keys.RATER_SCORES], pool[keys.INIT_SPEED].reshape(-1)
    )


@torch.no_grad()
def evaluate_on_pool(
    policy: FlowPolicy,
    pool: TensorDict,
    held_out: torch.Tensor,
    cfg_weight: float = 1.5,
    num_steps: int = 10,
    unconditional: bool = False,
    best_of: bool = True,
    seed: int = 0,
) -> dict[str, float]:
    """Standard-RFS metrics of the deployment policy on ``pool`` [N]; ``held_out`` [N] bool marks the held split.

    Keys: ``rfs/{held_out,rl_train,full}``, ``tr/{held_out,full}`` (%), ``intent/accuracy``,
    ``rfs/best_of_8_{held_out,full}``.
    """
    traj, predicted = deployment_trajectories(policy, pool, cfg_weight, num_steps, unconditional)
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
            props = decode(policy, pool, torch.full((n, NUM_INTENTS), NULL_INTENT), 1.0, num_steps, noise)
        else:
            props = decode(policy, pool, torch.arange(NUM_INTENTS).expand(n, -1), cfg_weight, num_steps)
        best = _score(pool, props).score.double().amax(-1)
        out["rfs/best_of_8_held_out"] = float(best[held].mean()) if held.any() else float("nan")
        out["rfs/best_of_8_full"] = float(best.mean())
    return out
