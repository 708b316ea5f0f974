"""The deployed decode, decomposed: one policy's standard RFS per scene under each way of choosing its intent.

DIAL deploys the intent model by letting its classifier pick the intent and decoding that intent's ODE with CFG
(DIAL §3.1; :func:`dial_trl.policy.deployment.deploy`). Whether a policy is good and whether its deployed decode is
good then differ by how good the classifier is, so each checkpoint is scored under (not in DIAL as a table; the
decomposition of the decisive experiment, reports/notes/2026-12-24-decisive-experiment-plan.md):

- ``classifier``: the classifier's intent at the deployment CFG weight (DIAL's deployed policy);
- ``classifier_w1``: the classifier's intent without guidance (w = 1);
- ``null``: the NULL intent, w = 1 (the intent model's unconditional branch; the only decode of ordinary SFT);
- ``oracle``: the logged intent at the deployment weight (what a perfect classifier would deploy);
- ``refit``: a classifier refit on other frames (:func:`refit_classifier`, e.g. the RL-train pool frames, never
  the scenes scored) at the deployment weight: how much of the classifier's deficit is the label shift between the
  SFT demonstrations and the pool.

Every decode is the deterministic mode (x0 = 0) with the same number of ODE steps, so two decodes of one scene
differ only by the intent and the weight.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping, Sequence

import torch
from tensordict import TensorDictBase

from dial_trl import keys
from dial_trl.flow_time import NUM_STEPS
from dial_trl.policy.deployment import deploy, eval_mode, intent_logits
from dial_trl.policy.guidance import DEPLOYMENT_WEIGHT
from dial_trl.policy.model import FlowPolicy
from dial_trl.rewards.rfs import rater_feedback_score

#: The decodes of the module doc, in the order reports list them.
DECODES = ("classifier", "classifier_w1", "null", "oracle", "refit")
#: The refit's settings (fixed before any result: reports/notes/2026-12-24-decisive-experiment-plan.md):
#: full-batch Adam from the policy's own classifier weights.
REFIT_STEPS = 300
REFIT_LR = 1e-3


@torch.no_grad()
def _prefixes(policy: FlowPolicy, frames: Mapping[str, torch.Tensor], batch_size: int = 256) -> torch.Tensor:
    n = frames[policy.observation_keys[0]].shape[0]
    with eval_mode(policy):
        return torch.cat(
            [
                policy.encode({k: frames[k][s : s + batch_size] for k in policy.observation_keys}).cpu()
                for s in range(0, n, batch_size)
            ]
        )


def refit_classifier(
    policy: FlowPolicy,
    frames: TensorDictBase,
    *,
    steps: int = REFIT_STEPS,
    lr: float = REFIT_LR,
) -> torch.nn.Module:
    """A copy of ``policy``'s intent classifier trained further on ``frames`` [N] (their ``keys.INTENT`` labels,
    cross-entropy, full-batch Adam, ``steps`` steps at ``lr``) on the frozen scene encoder's prefixes; the policy is
    not changed; the result is deterministic (no sampling). Returns the new classifier (``prefix [B, P, D] ->
    logits [B, 8]``, on the CPU, float32), in eval mode."""
    if steps < 0 or lr <= 0:
        raise ValueError(f"steps must be >= 0 and lr > 0, got steps={steps}, lr={lr}")
    prefix = _prefixes(policy, frames)
    labels = frames[keys.INTENT].reshape(-1).long().cpu()
    head = copy.deepcopy(policy.classifier).cpu().float()
    head.train()
    optim = torch.optim.Adam(head.parameters(), lr=lr)
    with torch.enable_grad():
        for _ in range(steps):
            optim.zero_grad(set_to_none=True)
            loss = torch.nn.functional.cross_entropy(head(prefix.float()), labels)
            loss.backward()
            optim.step()
    return head.eval()


def _score(pool: TensorDictBase, traj: torch.Tensor) -> torch.Tensor:
    return rater_feedback_score(
        traj, pool[keys.RATER_TRAJECTORIES], pool[keys.RATER_SCORES], pool[keys.INIT_SPEED].reshape(-1)
    ).score.double()


@torch.no_grad()
def decode_scores(
    policy: FlowPolicy,
    pool: TensorDictBase,
    *,
    decodes: Sequence[str] = DECODES,
    cfg_weight: float = DEPLOYMENT_WEIGHT,
    num_steps: int = NUM_STEPS,
    unconditional: bool = False,
    refit: torch.nn.Module | None = None,
) -> dict[str, torch.Tensor]:
    """Per-scene standard RFS [N] (float64) of ``policy`` on ``pool`` [N] under each of ``decodes`` (module doc),
    plus ``accuracy/<decode>`` [N] (1.0 where the decoded intent is the logged one) for the classifier decodes.

    ``unconditional``: a model trained without intents (ordinary SFT), which has only the ``null`` decode; the
    other names are left out. ``refit``: the classifier :func:`refit_classifier` returned, needed for ``refit``.
    """
    unknown = sorted(set(decodes) - set(DECODES))
    if unknown:
        raise ValueError(f"unknown decode(s) {unknown}: the decodes are {list(DECODES)}")
    if "refit" in decodes and refit is None and not unconditional:
        raise ValueError("the 'refit' decode needs the refit classifier (refit_classifier)")
    logged = pool[keys.INTENT].reshape(-1).long()
    out: dict[str, torch.Tensor] = {}
    for name in decodes:
        if unconditional and name != "null":
            continue
        if name == "null":
            dep = deploy(policy, pool, num_steps=num_steps, unconditional=True)
        elif name == "classifier":
            dep = deploy(policy, pool, cfg_weight=cfg_weight, num_steps=num_steps)
        elif name == "classifier_w1":
            dep = deploy(policy, pool, cfg_weight=1.0, num_steps=num_steps)
        elif name == "oracle":
            dep = deploy(policy, pool, cfg_weight=cfg_weight, num_steps=num_steps, intent=logged)
        else:
            chosen = refit(_prefixes(policy, pool).float()).argmax(-1)
            dep = deploy(policy, pool, cfg_weight=cfg_weight, num_steps=num_steps, intent=chosen)
        out[name] = _score(pool, dep.trajectory)
        if name in ("classifier", "classifier_w1", "refit"):
            out[f"accuracy/{name}"] = (dep.intent.reshape(-1) == logged).double()
    return out


def classifier_accuracy(policy: FlowPolicy, frames: TensorDictBase, head: torch.nn.Module | None = None) -> float:
    """Share of ``frames`` whose logged intent the classifier (``head``, default the policy's own) names."""
    if head is None:
        logits = intent_logits(policy, frames)
    else:
        with torch.no_grad():
            logits = head(_prefixes(policy, frames).float())
    return float((logits.argmax(-1) == frames[keys.INTENT].reshape(-1).long()).double().mean())
