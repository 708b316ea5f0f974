"""Deployment inference, the one decode path of the project (DIAL §3.1): the intent classifier on the scene
context picks the intent, and the ODE with classifier-free guidance decodes one trajectory

    v_w(x, t | c) = v(x, t | ∅) + w · (v(x, t | c) − v(x, t | ∅)),    x_{t+Δ} = x_t + Δ · v_w(x_t, t | c)

from x_0 = 0 (the prior's mode), 10 steps on the grid of :mod:`dial_trl.flow_time`. The ordinary-SFT baseline
decodes with the NULL intent and no guidance (w = 1). A decode of a *requested* intent may use the intent-adaptive
weight of :mod:`dial_trl.policy.guidance` (more guidance for requests the classifier finds unlikely). Optionally
the classifier may abstain: a scene whose top intent probability is below ``min_confidence`` decodes with NULL
(then v_w = v(x, t | ∅), the unguided decode of the same model) instead of amplifying an uncertain intent with
CFG; the default 0 never abstains. Evaluation, the
submission writer, the gallery, diversity and best-of-K proposals (many intents or noises per scene:
:func:`ode_decode`) and the TensorDict module :class:`dial_trl.policy.actor.DeploymentPolicy` all decode through
this module.
"""

from __future__ import annotations

import contextlib
import dataclasses
from collections.abc import Iterator, Mapping

import torch
from torch import nn

from dial_trl import flow_time, keys
from dial_trl.flow_time import NUM_STEPS
from dial_trl.intents import NULL_INTENT
from dial_trl.policy.guidance import DEPLOYMENT_WEIGHT, adaptive_cfg_weight, check_cfg_slope
from dial_trl.policy.model import FlowPolicy
from dial_trl.policy.samplers import sample_chain

#: Scenes encoded per forward pass (bounds memory for a pool of any size).
BATCH_SIZE = 256
#: Trajectories (scenes x decodes per scene) per ODE forward of :func:`ode_decode`. Measured on 2 CPU cores
#: (reports/perf.md): decoding 64 proposals for each of 24 scenes took 60.6 s as one chunk of 1536 rows and 36.4 s
#: in chunks of 512, with bit-identical trajectories; chunks under 256 rows changed the trajectories by ~2e-5
#: (other matmul kernels), so 512 is both fast and exact.
MAX_ROWS = 512


@contextlib.contextmanager
def eval_mode(module: nn.Module) -> Iterator[nn.Module]:
    """``module.eval()`` inside the block, the previous train/eval mode restored after it (also on errors)."""
    was_training = module.training
    module.eval()
    try:
        yield module
    finally:
        module.train(was_training)


def _device(policy: FlowPolicy) -> torch.device:
    return next(policy.parameters()).device


def _obs(obs: Mapping[str, torch.Tensor], policy: FlowPolicy, s: int, e: int) -> dict[str, torch.Tensor]:
    """Scenes s…e of ``obs`` on the policy's device (the decodes below return CPU tensors, wherever it runs)."""
    device = _device(policy)
    return {key: obs[key][s:e].to(device, non_blocking=True) for key in policy.observation_keys}


def _decode_with_prefix(
    policy: FlowPolicy,
    prefix: torch.Tensor,
    intents: torch.Tensor,
    *,
    cfg_weight: float | torch.Tensor,
    num_steps: int,
    noise: torch.Tensor | None = None,
) -> torch.Tensor:
    """Decode ``intents`` [B, K] for the B scenes of ``prefix`` → trajectories in metres [B, K, 20, 2];
    ``cfg_weight`` one weight or one per decode, [B, K]."""
    b, k = intents.shape
    if isinstance(cfg_weight, torch.Tensor):
        if cfg_weight.shape != intents.shape:
            raise ValueError(f"per-decode CFG weights must be {tuple(intents.shape)}, got {tuple(cfg_weight.shape)}")
        cfg_weight = cfg_weight.reshape(-1).to(prefix.device)
    x0 = (
        torch.zeros(b * k, keys.FUTURE_STEPS, keys.WAYPOINT_DIM, device=prefix.device)
        if noise is None
        else noise.reshape(-1, keys.FUTURE_STEPS, keys.WAYPOINT_DIM)
    )
    group = torch.arange(b, device=prefix.device).repeat_interleave(k)
    chain, _ = sample_chain(
        lambda x, t, c, g: policy.velocity(prefix[g], x, t, c),
        x0,
        intents.reshape(-1),
        group,
        times=flow_time.time_grid(num_steps, device=prefix.device),
        sampler="ode",
        noise_level=0.0,
        cfg_weight=cfg_weight,
        null_intent=NULL_INTENT,
    )
    return policy.normalizer.denormalize_action(chain[:, -1]).reshape(b, k, keys.FUTURE_STEPS, keys.WAYPOINT_DIM)


@torch.no_grad()
def ode_decode(
    policy: FlowPolicy,
    obs: Mapping[str, torch.Tensor],
    intents: torch.Tensor,
    *,
    cfg_weight: float | torch.Tensor = DEPLOYMENT_WEIGHT,
    num_steps: int = NUM_STEPS,
    noise: torch.Tensor | None = None,
    batch_size: int = BATCH_SIZE,
    max_rows: int = MAX_ROWS,
) -> torch.Tensor:
    """ODE-decode trajectories (metres) for scenes ``obs`` [N] under intents [N, K] → [N, K, 20, 2].

    Each scene's prefix is encoded once for its K decodes. ``noise`` [N, K, 20, 2] defaults to zeros (a
    deterministic decode); NULL intents with ``cfg_weight`` 1 are the unconditional decode. ``cfg_weight`` is one
    weight or one per decode, [N, K] (e.g. :func:`dial_trl.policy.guidance.adaptive_cfg_weight`). Scenes are decoded in
    chunks of at most ``batch_size`` scenes and ``max_rows`` trajectories (at least one scene): large activations
    fall out of the CPU caches (:data:`MAX_ROWS`).
    """
    n, k = intents.shape[0], max(int(intents.shape[1]), 1)
    chunk = max(1, min(batch_size, max_rows // k))
    out = []
    with eval_mode(policy):
        for s in range(0, n, chunk):
            e = min(s + chunk, n)
            prefix = policy.encode(_obs(obs, policy, s, e))
            out.append(
                _decode_with_prefix(
                    policy,
                    prefix,
                    intents[s:e].to(prefix.device),
                    cfg_weight=cfg_weight[s:e] if isinstance(cfg_weight, torch.Tensor) else cfg_weight,
                    num_steps=num_steps,
                    noise=None if noise is None else noise[s:e].to(prefix.device),
                ).cpu()
            )
    return torch.cat(out)


@torch.no_grad()
def intent_logits(policy: FlowPolicy, obs: Mapping[str, torch.Tensor], *, batch_size: int = BATCH_SIZE) -> torch.Tensor:
    """The intent classifier's logits [N, 8] for scenes ``obs`` [N]."""
    n = obs[policy.observation_keys[0]].shape[0]
    with eval_mode(policy):
        return torch.cat(
            [
                policy.intent_logits(policy.encode(_obs(obs, policy, s, s + batch_size))).cpu()
                for s in range(0, n, batch_size)
            ]
        )


def check_min_confidence(min_confidence: float) -> float:
    """``min_confidence`` itself; ``ValueError`` unless it is a probability in [0, 1]."""
    if not 0.0 <= min_confidence <= 1.0:
        raise ValueError(f"min_confidence is a probability in [0, 1], got {min_confidence}")
    return min_confidence


def abstains(logits: torch.Tensor, min_confidence: float) -> torch.Tensor:
    """[N] bool: where the classifier (``logits`` [N, 8]) puts less than ``min_confidence`` on its top intent, so
    the deployment decode uses NULL (module doc); 0 never abstains."""
    if check_min_confidence(min_confidence) == 0.0:
        return torch.zeros(logits.shape[0], dtype=torch.bool, device=logits.device)
    return logits.softmax(-1).amax(-1) < min_confidence


@dataclasses.dataclass
class Deployment:
    """What the deployment decode produced for N scenes."""

    trajectory: torch.Tensor  # [N, 20, 2] metres, ego frame
    intent: torch.Tensor  # [N] the intent decoded with (the classifier's, the given one, or NULL)
    logits: torch.Tensor  # [N, 8] the classifier's


@torch.no_grad()
def deploy(
    policy: FlowPolicy,
    obs: Mapping[str, torch.Tensor],
    *,
    cfg_weight: float = DEPLOYMENT_WEIGHT,
    num_steps: int = NUM_STEPS,
    unconditional: bool = False,
    intent: torch.Tensor | None = None,
    min_confidence: float = 0.0,
    cfg_slope: float = 0.0,
    batch_size: int = BATCH_SIZE,
) -> Deployment:
    """The deployed policy on scenes ``obs`` [N]: classifier intent → ODE with CFG weight ``cfg_weight``.

    ``unconditional``: the ordinary-SFT baseline (NULL intent, w = 1). ``intent`` [N]: decode these intents instead
    of the classifier's (to see what an intent does; the logits are still returned). ``min_confidence`` in [0, 1]:
    scenes whose classifier puts less probability than this on its top intent decode with NULL (module doc); their
    ``Deployment.intent`` is then NULL. It applies to the classifier's intent only. ``cfg_slope`` α ≥ 0: a given
    ``intent`` is decoded with the intent-adaptive weight w + α·(max_j p_j − p_c) of the classifier's
    probabilities (:mod:`dial_trl.policy.guidance`); the classifier's own intent always gets w itself, so α does
    not change the deployed decode.
    """
    check_min_confidence(min_confidence)
    check_cfg_slope(cfg_slope)
    n = obs[policy.observation_keys[0]].shape[0]
    trajs, intents, logits = [], [], []
    with eval_mode(policy):
        for s in range(0, n, batch_size):
            e = min(s + batch_size, n)
            prefix = policy.encode(_obs(obs, policy, s, e))
            lg = policy.intent_logits(prefix)
            if unconditional:
                c, w = torch.full((e - s,), NULL_INTENT, dtype=torch.long, device=prefix.device), 1.0
            elif intent is not None:
                c, w = intent[s:e].reshape(-1).long().to(prefix.device), cfg_weight
                if cfg_slope > 0:
                    w = adaptive_cfg_weight(lg, c[:, None], cfg_weight, cfg_slope)
            else:
                c, w = lg.argmax(-1), cfg_weight
                if min_confidence > 0:
                    c = torch.where(abstains(lg, min_confidence), torch.full_like(c, NULL_INTENT), c)
            trajs.append(_decode_with_prefix(policy, prefix, c[:, None], cfg_weight=w, num_steps=num_steps)[:, 0].cpu())
            intents.append(c.cpu())
            logits.append(lg.cpu())
    return Deployment(torch.cat(trajs), torch.cat(intents), torch.cat(logits))
