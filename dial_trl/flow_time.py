"""The flow-matching time convention, written once (pi0, lerobot ``flow_matching.py``, Flow-GRPO).

**t = 1 is noise, t = 0 is data.** The interpolant and its velocity target are

    x_t = t · ε + (1 − t) · a,        u = dx_t/dt = ε − a,

so integrating dx/dt = v from t = 1 down to t = 0 carries noise ε to an action a. Sampling walks a decreasing grid
t_0 = 1 > t_1 > … > t_N = 0 (DIAL §3.4 uses the SDE sampler over such a grid; N = 10 by default).
"""

from __future__ import annotations

import torch

NOISE_TIME = 1.0
DATA_TIME = 0.0
#: Denoising steps N of a decode or a rollout (DIAL §4.1 and the flow-sampling convention: 10 Euler steps).
NUM_STEPS = 10
#: pi0's training-time distribution t = Beta(α, β)·(1 − t_min) + t_min: α = 1.5, β = 1 favour the noisy end, t_min
#: keeps the velocity target finite.
TIME_ALPHA, TIME_BETA, TIME_MIN = 1.5, 1.0, 0.001


def interpolate(actions: torch.Tensor, noise: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """x_t = t·ε + (1 − t)·a; ``t`` broadcasts from the left over the trailing [T, d] dimensions."""
    t = _expand_time(t, actions)
    return t * noise + (1.0 - t) * actions


def target_velocity(actions: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
    """u = ε − a, the velocity of the straight path from data (t = 0) to noise (t = 1)."""
    return noise - actions


def predicted_data(x: torch.Tensor, t: torch.Tensor, velocity: torch.Tensor) -> torch.Tensor:
    """x̂0 = x − t·v (the action the velocity points at)."""
    return x - _expand_time(t, x) * velocity


def predicted_noise(x: torch.Tensor, t: torch.Tensor, velocity: torch.Tensor) -> torch.Tensor:
    """x̂1 = x + (1 − t)·v (the noise the velocity came from)."""
    return x + (1.0 - _expand_time(t, x)) * velocity


def time_grid(num_steps: int, dtype: torch.dtype = torch.float32, device: torch.device | None = None) -> torch.Tensor:
    """Linear grid t_0 = 1 > … > t_N = 0 with ``num_steps + 1`` points."""
    if num_steps < 1:
        raise ValueError(f"num_steps must be >= 1, got {num_steps}")
    return torch.linspace(NOISE_TIME, DATA_TIME, num_steps + 1, dtype=dtype, device=device)


def sample_training_time(
    batch_shape: torch.Size | tuple[int, ...],
    *,
    alpha: float = TIME_ALPHA,
    beta: float = TIME_BETA,
    t_min: float = TIME_MIN,
    generator: torch.Generator | None = None,
    device: torch.device | None = None,
) -> torch.Tensor:
    """pi0's time distribution t = Beta(α, β)·(1 − t_min) + t_min (α = 1.5, β = 1 favours the noisy end).

    Beta samples are drawn through two Gamma variates so that a ``generator`` makes them reproducible.
    """
    shape = torch.Size(batch_shape)
    if generator is None:
        u = torch.distributions.Beta(torch.tensor(alpha), torch.tensor(beta)).sample(shape)
    else:
        ga = torch._standard_gamma(torch.full(shape, alpha), generator=generator)
        gb = torch._standard_gamma(torch.full(shape, beta), generator=generator)
        u = ga / (ga + gb)
    t = u * (1.0 - t_min) + t_min
    return t.to(device) if device is not None else t


def _expand_time(t: torch.Tensor | float, like: torch.Tensor) -> torch.Tensor:
    if not torch.is_tensor(t):
        return torch.as_tensor(t, dtype=like.dtype, device=like.device)
    t = t.to(like.dtype)
    while t.dim() < like.dim():
        t = t.unsqueeze(-1)
    return t
