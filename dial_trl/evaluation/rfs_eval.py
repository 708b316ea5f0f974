"""Evaluate a flow policy on the RFS pool with the standard WOD-E2E RFS (DIAL §4.1 protocol).

Deployment decoding (DIAL §3.1): the classifier predicts the intent, the ODE with CFG decodes one trajectory. The
ordinary-SFT baseline decodes unconditionally (NULL intent, no guidance). Reported per split (held-out = the 100 of
the hash split, rl_train = the other 338, full = all 438): RFS frame mean, trust-region rate, classifier accuracy
against the logged future's intent, and a quick best-of-8 ceiling: one ODE decode per intent (for the baseline,
eight random-noise decodes) and the best standard RFS among them.

Under torchrun (``dist``) every rank calls :func:`evaluate_on_pool`; each decodes its contiguous share of the frames
and the decodes are gathered before scoring, so all ranks return the single-process metrics (to float round-off:
the decode batches are cut at other frames). The scoring itself is cheap and runs on every rank.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

import torch
from tensordict import TensorDict

from dial_trl import keys
from dial_trl.flow_time import NUM_STEPS
from dial_trl.intents import NULL_INTENT, NUM_INTENTS
from dial_trl.policy.deployment import abstains, deploy, ode_decode
from dial_trl.policy.guidance import DEPLOYMENT_WEIGHT
from dial_trl.policy.model import FlowPolicy
from dial_trl.rewards.rfs import rater_feedback_score

if TYPE_CHECKING:  # a torchrun context is passed in; the library never starts one
    from dial_trl.runtime.distributed import Distributed


def _score(pool: TensorDict, traj: torch.Tensor):
    return rater_feedback_score(
        traj, pool[keys.RATER_TRAJECTORIES], pool[keys.RATER_SCORES], pool[keys.INIT_SPEED].reshape(-1)
    )


def sharded(decode: Callable[[slice], torch.Tensor], n: int, dist: Distributed | None) -> torch.Tensor:
    """``decode(rows)`` → a tensor over those rows of ``n``: one call over all of them in one process; under
    torchrun each rank's share (:meth:`Distributed.rows`), gathered in row order on every rank."""
    if dist is None or not dist.enabled or n < dist.world_size:
        return decode(slice(0, n))
    return dist.gather_rows(decode(dist.rows(n)))


@torch.no_grad()
def evaluate_on_pool(
    policy: FlowPolicy,
    pool: TensorDict,
    held_out: torch.Tensor,
    *,
    cfg_weight: float = DEPLOYMENT_WEIGHT,
    num_steps: int = NUM_STEPS,
    unconditional: bool = False,
    best_of: bool = True,
    seed: int = 0,
    adherence_weights: Sequence[float] = (),
    adherence_slopes: Sequence[float] = (),
    min_confidence: float = 0.0,
    test: torch.Tensor | None = None,
    dist: Distributed | None = None,
) -> dict[str, float]:
    """Standard-RFS metrics of the deployment policy on ``pool`` [N]; ``held_out`` [N] bool marks the held split.
    With ``adherence_weights`` (and an intent model) the intent adherence of the held-out frames at those CFG
    weights is added (``adherence/w<w>/...``, :mod:`dial_trl.evaluation.adherence`); each α of
    ``adherence_slopes`` adds it under the intent-adaptive weight at the deployment weight ``cfg_weight``
    (``adherence-a<α>/w<w>/...``, :mod:`dial_trl.policy.guidance`).

    Keys: ``rfs/{held_out,rl_train,full}``, ``tr/{held_out,full}`` (%), ``intent/accuracy``,
    ``rfs/best_of_8_{held_out,full}``. ``test`` [N] bool marks a build's test split
    (:func:`dial_trl.splits.pool_split_masks`; disjoint from ``held_out``): it adds ``rfs/test``, ``tr/test`` and
    ``intent/accuracy_{held_out,test}``, and ``rl_train`` is then the frames in neither split. With
    ``min_confidence`` > 0 the deployment decode abstains to NULL where the classifier is less sure than that
    (:func:`~dial_trl.policy.deployment.deploy`), and ``intent/abstained`` (the fraction of frames that did) is
    added. ``dist``: sharded over the ranks of a torchrun job (module doc).
    """
    n = pool.batch_size[0]

    def deployed(rows: slice) -> torch.Tensor:  # trajectory [N, 20, 2] and logits [N, 8], packed in one tensor
        dep = deploy(
            policy,
            pool[rows],
            cfg_weight=cfg_weight,
            num_steps=num_steps,
            unconditional=unconditional,
            min_confidence=min_confidence,
        )
        return torch.cat([dep.trajectory.reshape(-1, keys.FUTURE_STEPS * 2), dep.logits], dim=-1)

    packed = sharded(deployed, n, dist)
    traj = packed[:, : keys.FUTURE_STEPS * 2].reshape(n, keys.FUTURE_STEPS, 2)
    logits = packed[:, keys.FUTURE_STEPS * 2 :]
    held = held_out.bool()
    tested = torch.zeros_like(held) if test is None else test.bool()
    if bool((held & tested).any()):
        raise ValueError("the held-out and test masks overlap: a frame is in one split at most")
    out = _split_metrics(pool, traj, logits.argmax(-1), held, tested, with_test=test is not None)
    if min_confidence > 0 and not unconditional:
        out["intent/abstained"] = float(abstains(logits, min_confidence).double().mean())
    if best_of:
        best = _best_of_8(
            policy, pool, cfg_weight=cfg_weight, num_steps=num_steps, unconditional=unconditional, seed=seed, dist=dist
        )
        out["rfs/best_of_8_held_out"] = float(best[held].mean()) if held.any() else float("nan")
        out["rfs/best_of_8_full"] = float(best.mean())
    if (adherence_weights or adherence_slopes) and not unconditional:
        out.update(
            _adherence(
                policy,
                pool,
                held,
                logits[held],
                cfg_weight=cfg_weight,
                num_steps=num_steps,
                adherence_weights=adherence_weights,
                adherence_slopes=adherence_slopes,
                dist=dist,
            )
        )
    return out


def _mean(x: torch.Tensor, mask: torch.Tensor) -> float:
    return float(x[mask].mean()) if mask.any() else float("nan")


def _split_metrics(
    pool: TensorDict,
    traj: torch.Tensor,
    predicted: torch.Tensor,
    held: torch.Tensor,
    tested: torch.Tensor,
    *,
    with_test: bool,
) -> dict[str, float]:
    """The deployed decode's standard RFS and trust-region rate per split, and the classifier's accuracy."""
    res = _score(pool, traj)
    score, inside = res.score.double(), res.inside.double()
    train = ~held & ~tested
    correct = (predicted == pool[keys.INTENT].reshape(-1)).double()
    out = {
        "rfs/held_out": _mean(score, held),
        "rfs/rl_train": _mean(score, train),
        "rfs/full": float(score.mean()),
        "tr/held_out": 100 * _mean(inside, held),
        "tr/full": 100 * float(inside.mean()),
        "intent/accuracy": float(correct.mean()),
    }
    if with_test:
        out["rfs/test"] = _mean(score, tested)
        out["tr/test"] = 100 * _mean(inside, tested)
        out["intent/accuracy_held_out"] = _mean(correct, held)
        out["intent/accuracy_test"] = _mean(correct, tested)
    return out


def _best_of_8(
    policy: FlowPolicy,
    pool: TensorDict,
    *,
    cfg_weight: float,
    num_steps: int,
    unconditional: bool,
    seed: int,
    dist: Distributed | None,
) -> torch.Tensor:
    """Per frame, the best standard RFS of 8 ODE proposals: one per intent at ``cfg_weight``, or for an ordinary
    model 8 NULL-intent decodes from seeded noise."""
    n = pool.batch_size[0]
    if unconditional:
        g = torch.Generator().manual_seed(seed)
        noise = torch.randn(n, NUM_INTENTS, keys.FUTURE_STEPS, 2, generator=g)
        null = torch.full((n, NUM_INTENTS), NULL_INTENT)
        props = sharded(
            lambda r: ode_decode(policy, pool[r], null[r], cfg_weight=1.0, num_steps=num_steps, noise=noise[r]),
            n,
            dist,
        )
    else:
        every = torch.arange(NUM_INTENTS).expand(n, -1)
        props = sharded(
            lambda r: ode_decode(policy, pool[r], every[r], cfg_weight=cfg_weight, num_steps=num_steps), n, dist
        )
    return _score(pool, props).score.double().amax(-1)


def _adherence(
    policy: FlowPolicy,
    pool: TensorDict,
    held: torch.Tensor,
    held_logits: torch.Tensor,
    *,
    cfg_weight: float,
    num_steps: int,
    adherence_weights: Sequence[float],
    adherence_slopes: Sequence[float],
    dist: Distributed | None,
) -> dict[str, float]:
    """Intent adherence of the held-out frames at ``adherence_weights`` and under each adaptive slope."""
    from dial_trl.evaluation.adherence import adherence_metrics, intent_adherence

    def decode(p: TensorDict, intents: torch.Tensor, w: float | torch.Tensor) -> torch.Tensor:
        per_row = isinstance(w, torch.Tensor)
        return sharded(
            lambda r: ode_decode(policy, p[r], intents[r], cfg_weight=w[r] if per_row else w, num_steps=num_steps),
            p.batch_size[0],
            dist,
        )

    out: dict[str, float] = {}
    for slope, weights in ((0.0, adherence_weights), *((a, (cfg_weight,)) for a in adherence_slopes)):
        if not weights:
            continue
        res = intent_adherence(  # feasible intents only: the same fractions as the report's all-intent decode
            policy,
            pool[held],
            cfg_weights=weights,
            num_steps=num_steps,
            decode=decode,
            all_intents=False,
            cfg_slope=slope,
            logits=held_logits if slope > 0 else None,
        )
        out.update(adherence_metrics(res))
    return out
