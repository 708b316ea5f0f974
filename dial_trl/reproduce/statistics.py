"""Intervals for claims made from few training seeds on shared scenes.

- :func:`t_interval`: the mean of paired margins over seeds with its Student-t interval on n − 1 degrees of
  freedom (three seeds: 4.30 standard errors for 95%, not 2).
- :func:`seeds_scenes_bootstrap`: a two-way bootstrap of a seeds × scenes table of margins, resampling the seeds
  and the scenes independently, so that an interval carries both the training noise and the noise of which scenes
  were drawn (every seed is scored on the same scenes, so their scene noise does not average out over seeds).

Spread convention: every "±" these functions feed is a 95% interval half-width, labelled as such where printed.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch


def _t_pdf(x: float, df: int) -> float:
    log_c = math.lgamma((df + 1) / 2) - math.lgamma(df / 2) - 0.5 * math.log(df * math.pi)
    return math.exp(log_c - (df + 1) / 2 * math.log1p(x * x / df))


def t_cdf(x: float, df: int) -> float:
    """P(T ≤ x) for Student's t with ``df`` degrees of freedom (composite Simpson rule on the density; |error|
    below 1e-9 for df ≥ 1 and |x| ≤ 100)."""
    if df < 1:
        raise ValueError(f"df must be at least 1, got {df}")
    a = abs(x)
    m = 4000  # even number of intervals
    h = a / m
    total = _t_pdf(0.0, df) + _t_pdf(a, df)
    for i in range(1, m):
        total += (4 if i % 2 else 2) * _t_pdf(i * h, df)
    half = total * h / 3
    return 0.5 + math.copysign(half, x)


def t_quantile(p: float, df: int) -> float:
    """The ``p`` quantile of Student's t with ``df`` degrees of freedom (bisection on :func:`t_cdf`)."""
    if not 0.0 < p < 1.0:
        raise ValueError(f"p must be in (0, 1), got {p}")
    if p < 0.5:
        return -t_quantile(1.0 - p, df)
    lo, hi = 0.0, 1.0
    while t_cdf(hi, df) < p:
        hi *= 2
        if hi > 1e6:
            raise ValueError(f"the {p} quantile of t({df}) is beyond 1e6")
    for _ in range(80):
        mid = (lo + hi) / 2
        if t_cdf(mid, df) < p:
            lo = mid
        else:
            hi = mid
    return (lo + hi) / 2


def t_interval(values: Sequence[float], level: float = 0.95) -> dict[str, float]:
    """Mean of ``values`` (e.g. per-seed paired margins) with its two-sided ``level`` interval on n − 1 degrees of
    freedom: ``{"mean", "half_width", "low", "high", "n", "sd"}`` (``sd``: the sample standard deviation). One
    value has no interval (``half_width`` is NaN)."""
    xs = [float(v) for v in values]
    n = len(xs)
    if n == 0:
        raise ValueError("t_interval needs at least one value")
    mean = sum(xs) / n
    if n == 1:
        return {"mean": mean, "half_width": math.nan, "low": math.nan, "high": math.nan, "n": 1, "sd": math.nan}
    sd = math.sqrt(sum((x - mean) ** 2 for x in xs) / (n - 1))
    half = t_quantile(0.5 + level / 2, n - 1) * sd / math.sqrt(n)
    return {"mean": mean, "half_width": half, "low": mean - half, "high": mean + half, "n": n, "sd": sd}


def seeds_scenes_bootstrap(
    margins: torch.Tensor, *, level: float = 0.95, draws: int = 10_000, seed: int = 0
) -> dict[str, float]:
    """Two-way bootstrap of the grand mean of ``margins`` [seeds, scenes] (module doc): each draw resamples the
    seeds with replacement and, independently, the scenes with replacement, and takes the mean of the resampled
    table. Returns ``{"mean", "low", "high", "level", "draws"}`` with the percentile interval. A deterministic
    function of its inputs and ``seed``."""
    m = torch.as_tensor(margins, dtype=torch.float64)
    if m.dim() != 2 or m.shape[0] < 1 or m.shape[1] < 1:
        raise ValueError(f"margins must be a [seeds, scenes] table, got shape {tuple(m.shape)}")
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must be in (0, 1), got {level}")
    s, n = m.shape
    g = torch.Generator().manual_seed(seed)
    out = torch.empty(draws, dtype=torch.float64)
    chunk = 500
    for start in range(0, draws, chunk):
        b = min(chunk, draws - start)
        rows = torch.randint(s, (b, s), generator=g)
        cols = torch.randint(n, (b, n), generator=g)
        # mean over the resampled table = mean_i mean_j m[rows_i, cols_j]: average the resampled columns per row
        col_means = torch.stack([m[:, c].mean(1) for c in cols])  # [b, s]: each seed's mean over the drawn scenes
        out[start : start + b] = col_means.gather(1, rows).mean(1)
    alpha = (1.0 - level) / 2
    low, high = torch.quantile(out, torch.tensor([alpha, 1.0 - alpha], dtype=torch.float64)).tolist()
    return {"mean": float(m.mean()), "low": low, "high": high, "level": level, "draws": draws}
