"""Synthetic scenes of the real shapes (frame schema plus raters), for benchmarks, tests and examples that need no
dataset: random ego history and BEV, three rater trajectories that drive roughly straight at the initial speed."""

from __future__ import annotations

import torch
from tensordict import TensorDict

from dial_trl import keys


def synthetic_scenes(
    n: int, *, seed: int = 0, speed_range: tuple[float, float] = (2.0, 17.0), rater_scores: torch.Tensor | None = None
) -> TensorDict:
    """``n`` scenes [n]; speeds uniform in ``speed_range``; rater scores random integers 0–10 unless
    ``rater_scores`` [3] (or [n, 3]) is given. Deterministic for ``seed``."""
    g = torch.Generator().manual_seed(seed)
    t = torch.arange(1, keys.FUTURE_STEPS + 1) * 0.25
    lo, hi = speed_range
    v = torch.rand(n, generator=g) * (hi - lo) + lo
    raters = torch.stack(
        [v[:, None, None] * t * (0.8 + 0.4 * torch.rand(n, 3, 1, generator=g)), torch.randn(n, 3, 1, generator=g) * t],
        dim=-1,
    )
    frames = {
        keys.STATE: torch.randn(n, keys.PAST_STEPS, keys.STATE_DIM, generator=g),
        keys.INIT_SPEED: v[:, None],
        keys.ROUTE: torch.randint(0, 4, (n, 1), generator=g),
        keys.BEV: torch.randint(0, 256, (n, 3, 64, 64), generator=g, dtype=torch.uint8),
        keys.ACTION: raters[:, 0],
        keys.RATER_TRAJECTORIES: raters,
    }
    frames[keys.RATER_SCORES] = (
        torch.randint(0, 11, (n, 3), generator=g).float()
        if rater_scores is None
        else torch.as_tensor(rater_scores, dtype=torch.float32).expand(n, 3).clone()
    )
    return TensorDict(frames, batch_size=[n])
