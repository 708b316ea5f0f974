"""Flow samplers over a decreasing time grid, their per-step Gaussians, and path log-probabilities.

Time convention (:mod:`dial_trl.flow_time`): t = 1 noise, t = 0 data. At step k, t = t_k, t' = t_{k+1},
Δ = t − t' > 0, v̂ the (guided) velocity, x̂0 = x − t·v̂, x̂1 = x + (1 − t)·v̂.

- ``"ode"`` (Euler): x' = x − Δ·v̂. Deterministic (deployment and evaluation).
- ``"sde"`` (Flow-GRPO, noise level a): σ = a·√(t/(1 − t)) (1 − t_1 in the denominator at t = 1);
  μ = x·(1 − σ²Δ/(2t)) − Δ·v̂·(1 + σ²(1 − t)/(2t)); s = σ·√Δ.
- ``"cps"`` (coefficients-preserving sampling, Wang & Yu 2025; noise level η, DIAL §4.1 uses 0.5):
  μ = (1 − t')·x̂0 + t'·cos(ηπ/2)·x̂1; s = t'·sin(ηπ/2). η = 0 is Euler; the last step (t' = 0) is deterministic.

A stochastic step draws x' = μ + s·ξ. Its log-density, in float32,
ℓ_k = −‖x' − μ‖²/(2s²) − D·log s − (D/2)·log 2π with D = T·d, is summed over the steps with s > 0 into the path
log-prob (DIAL §3.4: "its cumulative path log-probability is stored for policy-ratio replay"). Deterministic steps
are excluded (their density is a delta), and so is the θ-independent initial-noise term log N(x_0; 0, I).

Stochastic-step window (not in DIAL, which makes every step stochastic; Flow-GRPO's fast variant and MixGRPO
inject noise on a short window): with a window of W of the N steps, the steps outside it are Euler (ODE) steps,
so the path log-prob — and the ratio and the k3 KL built on it — is the sum over the W window steps only, and the
replay evaluates the network on the window's stored states only (about W/N of the full replay; no gradient ever
flows through the ODE prefix, whose states are stored). :func:`noise_window` builds the step mask.

Classifier-free guidance: v̂ = v_∅ + w·(v_c − v_∅), the conditional and NULL branches in one batched forward; w
is one number or one per row (the intent-adaptive weight of :mod:`dial_trl.policy.guidance`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import torch

from dial_trl import flow_time
from dial_trl.intents import NULL_INTENT

SamplerName = Literal["ode", "sde", "cps"]
SAMPLERS: tuple[str, ...] = ("ode", "sde", "cps")
#: velocity_fn(x [M, T, d], t [M], intent [M], group [M]) → v [M, T, d]; ``group`` indexes the prefix row.
VelocityFn = Callable[[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]


@dataclass(frozen=True)
class NoiseShard:
    """This process's ``rows`` of a batch of ``total`` samples whose Gaussian noise is drawn whole.

    Under torchrun every rank draws the noise of the *global* batch from the same seeded stream and keeps its own
    rows, so each sample gets the noise one process would have drawn for it, at any world size (the
    draws are a few floats per sample, negligible beside the network). ``rows`` is contiguous in the flattened
    batch order.
    """

    total: int
    rows: slice


def standard_normal(
    shape: tuple[int, ...],
    *,
    generator: torch.Generator | None,
    device: torch.device | str,
    dtype: torch.dtype = torch.float32,
    shard: NoiseShard | None = None,
) -> torch.Tensor:
    """N(0, I) of ``shape`` [M, ...] from ``generator``, on ``device``.

    The numbers come from the generator's own device (a CPU generator feeding a CUDA batch draws on the CPU and
    copies: the same stream as a CPU run); with ``shard`` they are the shard's rows of a [total, ...] draw.
    """
    where = generator.device if generator is not None else device
    if shard is None:
        return torch.randn(shape, generator=generator, device=where, dtype=dtype).to(device)
    if shard.rows.stop - shard.rows.start != shape[0] or shard.rows.stop > shard.total:
        raise ValueError(f"noise shard rows {shard.rows} of {shard.total} do not match a batch of {shape[0]}")
    full = torch.randn((shard.total, *shape[1:]), generator=generator, device=where, dtype=dtype)
    return full[shard.rows].to(device)


def step_mean_std(
    sampler: str,
    x: torch.Tensor,
    t: torch.Tensor,
    t_next: torch.Tensor,
    velocity: torch.Tensor,
    *,
    noise_level: float,
    t_first: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean [M, T, d] and std [M, 1, 1] of one step for times ``t``/``t_next`` [M].

    ``t_first`` is t_1, used by the SDE at t = 1 (defaults to ``t_next``).
    """
    tt = flow_time._expand_time(t, x)
    tn = flow_time._expand_time(t_next, x)
    delta = tt - tn
    if sampler == "ode":
        return x - delta * velocity, torch.zeros_like(tt)
    if sampler == "sde":
        tf = flow_time._expand_time(t_next if t_first is None else t_first, x)
        denom = torch.where(tt >= 1.0, 1.0 - tf, 1.0 - tt)
        sigma = noise_level * torch.sqrt(tt / denom)
        mean = x * (1 - sigma**2 * delta / (2 * tt)) - delta * velocity * (1 + sigma**2 * (1 - tt) / (2 * tt))
        return mean, sigma * torch.sqrt(delta)
    if sampler == "cps":
        x0 = x - tt * velocity
        x1 = x + (1 - tt) * velocity
        angle = noise_level * math.pi / 2
        return (1 - tn) * x0 + tn * math.cos(angle) * x1, tn * math.sin(angle)
    raise ValueError(f"sampler must be one of {SAMPLERS}, got {sampler!r}")


def gaussian_log_prob(x_next: torch.Tensor, mean: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
    """Exact isotropic Gaussian log-density summed over the trailing [T, d]; 0 where std = 0 (excluded step)."""
    d = x_next.shape[-1] * x_next.shape[-2]
    s = std.reshape(std.shape[:-2]).expand(x_next.shape[:-2])
    stochastic = s > 0
    safe = torch.where(stochastic, s, torch.ones_like(s))
    sq = ((x_next - mean) ** 2).sum(dim=(-1, -2))
    lp = -sq / (2 * safe**2) - d * torch.log(safe) - 0.5 * d * math.log(2 * math.pi)
    return torch.where(stochastic, lp, torch.zeros_like(lp))


def guided_velocity(
    velocity_fn: VelocityFn,
    x: torch.Tensor,
    t: torch.Tensor,
    intent: torch.Tensor,
    group: torch.Tensor,
    *,
    cfg_weight: float | torch.Tensor,
    null_intent: int,
) -> torch.Tensor:
    """v̂ = v_∅ + w·(v_c − v_∅), both branches in one forward; a float w = 1 skips the NULL branch. ``cfg_weight``
    may be one weight per row, [M] (:mod:`dial_trl.policy.guidance`)."""
    if isinstance(cfg_weight, torch.Tensor):
        if cfg_weight.shape != (x.shape[0],):
            raise ValueError(f"per-row CFG weights must be [{x.shape[0]}], got {tuple(cfg_weight.shape)}")
        cfg_weight = cfg_weight.to(device=x.device, dtype=torch.float32).reshape(-1, *([1] * (x.dim() - 1)))
    elif cfg_weight == 1.0:
        return velocity_fn(x, t, intent, group)
    both = velocity_fn(
        torch.cat([x, x]),
        torch.cat([t, t]),
        torch.cat([intent, torch.full_like(intent, null_intent)]),
        torch.cat([group, group]),
    )
    v_c, v_null = both.chunk(2)
    return v_null + cfg_weight * (v_c - v_null)


def stochastic_step_count(sampler: str, num_steps: int) -> int:
    """How many of ``num_steps`` steps can draw noise: all of them for the SDE, all but the last for CPS (its last
    step, t' = 0, is deterministic), none for the ODE."""
    return {"ode": 0, "sde": num_steps, "cps": num_steps - 1}[sampler]


def noise_window(
    sampler: str,
    num_steps: int,
    size: int | None,
    start: int = 0,
    *,
    device: torch.device | str = "cpu",
) -> torch.Tensor | None:
    """The stochastic-step mask [N] (bool) of a window of ``size`` steps starting at step ``start``, or None for the
    whole path (``size`` None, or every step that can be stochastic). Steps are counted from t = 1 (noise); ``start
    + size`` may not pass the last step that can draw noise (:func:`stochastic_step_count`)."""
    if size is None:
        return None
    limit = stochastic_step_count(sampler, num_steps)
    if not 1 <= size <= limit:
        raise ValueError(
            f"a noise window of {size} steps: the {sampler} sampler with {num_steps} steps has {limit} steps that can "
            "draw noise (1 to that many; None for the whole path)"
        )
    if not 0 <= start <= limit - size:
        raise ValueError(f"a noise window of {size} steps cannot start at step {start} (0 to {limit - size})")
    if size == limit:
        return None
    mask = torch.zeros(num_steps, dtype=torch.bool, device=device)
    mask[start : start + size] = True
    return mask


def sample_chain(
    velocity_fn: VelocityFn,
    noise: torch.Tensor,
    intent: torch.Tensor,
    group: torch.Tensor,
    *,
    times: torch.Tensor,
    sampler: str,
    noise_level: float,
    cfg_weight: float | torch.Tensor = 1.0,
    null_intent: int = NULL_INTENT,
    generator: torch.Generator | None = None,
    shard: NoiseShard | None = None,
    stochastic_steps: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Run the sampler from ``noise`` [M, T, d] over ``times`` [N+1].

    Returns the chain [M, N+1, T, d] (x_0 = noise … x_N = sample) and per-step log-probs [M, N] (0 at
    deterministic steps). ``cfg_weight``: one weight, or one per row [M]. All maths in float32. ``shard``: these
    M rows are part of a larger batch whose step noise is drawn whole (:class:`NoiseShard`).
    ``stochastic_steps``: the noise window's mask [N] (:func:`noise_window`); steps outside it are ODE steps.
    """
    if sampler not in SAMPLERS:
        raise ValueError(f"sampler must be one of {SAMPLERS}, got {sampler!r}")
    x = noise.float()
    chain, logps = [x], []
    m = x.shape[0]
    for k in range(times.shape[0] - 1):
        t = times[k].expand(m)
        t_next = times[k + 1].expand(m)
        v = guided_velocity(velocity_fn, x, t, intent, group, cfg_weight=cfg_weight, null_intent=null_intent)
        kind = sampler if stochastic_steps is None or bool(stochastic_steps[k]) else "ode"
        mean, std = step_mean_std(kind, x, t, t_next, v.float(), noise_level=noise_level, t_first=times[1].expand(m))
        if bool((std == 0).all()):  # ODE steps and the last CPS step: no noise is drawn
            x_next = mean
        else:
            xi = standard_normal(x.shape, generator=generator, device=x.device, dtype=x.dtype, shard=shard)
            x_next = mean + std * xi
        logps.append(gaussian_log_prob(x_next, mean, std))
        chain.append(x_next)
        x = x_next
    return torch.stack(chain, dim=1), torch.stack(logps, dim=1)


def replay_step_log_prob(
    velocity_fn: VelocityFn,
    chain: torch.Tensor,
    intent: torch.Tensor,
    group: torch.Tensor,
    *,
    times: torch.Tensor,
    sampler: str,
    noise_level: float,
    cfg_weight: float | torch.Tensor = 1.0,
    null_intent: int = NULL_INTENT,
    stochastic_steps: torch.Tensor | None = None,
) -> torch.Tensor:
    """Per-step log-probs [M, N] of a STORED chain [M, N+1, T, d] under the current velocity, in one batched
    network call over all steps; the Gaussians are evaluated at the stored x_{k+1} (never resampled).
    ``cfg_weight``: one weight, or the rollout's per-row weights [M]. ``stochastic_steps``: the noise window the
    chain was sampled with, [N] or one per row [M, N]; only those steps are evaluated (the others are ODE steps:
    log-prob 0), from their stored states."""
    m, n1 = chain.shape[:2]
    n = n1 - 1
    if stochastic_steps is not None and not bool(stochastic_steps.all()):
        return _replay_window(
            velocity_fn,
            chain,
            intent,
            group,
            stochastic_steps.expand(m, n),
            times=times,
            sampler=sampler,
            noise_level=noise_level,
            cfg_weight=cfg_weight,
            null_intent=null_intent,
        )
    x = chain[:, :-1].reshape(m * n, *chain.shape[2:])
    t = times[:-1].repeat(m)
    t_next = times[1:].repeat(m)
    rep = lambda z: z.repeat_interleave(n, dim=0)  # noqa: E731
    w = rep(cfg_weight) if isinstance(cfg_weight, torch.Tensor) else cfg_weight
    v = guided_velocity(velocity_fn, x, t, rep(intent), rep(group), cfg_weight=w, null_intent=null_intent)
    mean, std = step_mean_std(sampler, x, t, t_next, v.float(), noise_level=noise_level, t_first=times[1].expand(m * n))
    lp = gaussian_log_prob(chain[:, 1:].reshape(m * n, *chain.shape[2:]), mean, std)
    return lp.reshape(m, n)


def _replay_window(
    velocity_fn: VelocityFn,
    chain: torch.Tensor,
    intent: torch.Tensor,
    group: torch.Tensor,
    mask: torch.Tensor,
    *,
    times: torch.Tensor,
    sampler: str,
    noise_level: float,
    cfg_weight: float | torch.Tensor,
    null_intent: int,
) -> torch.Tensor:
    """:func:`replay_step_log_prob` on the (row, step) pairs of ``mask`` [M, N] only, one batched network call."""
    m, n = mask.shape
    rows, steps = mask.nonzero(as_tuple=True)  # row-major, as the full replay orders its rows
    x = chain[rows, steps]
    t, t_next = times[steps], times[steps + 1]
    w = cfg_weight[rows] if isinstance(cfg_weight, torch.Tensor) else cfg_weight
    v = guided_velocity(velocity_fn, x, t, intent[rows], group[rows], cfg_weight=w, null_intent=null_intent)
    t_first = times[1].expand(rows.numel())
    mean, std = step_mean_std(sampler, x, t, t_next, v.float(), noise_level=noise_level, t_first=t_first)
    out = torch.zeros(m, n, dtype=mean.dtype, device=mean.device)
    out[rows, steps] = gaussian_log_prob(chain[rows, steps + 1], mean, std)
    return out
