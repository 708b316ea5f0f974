"""Expected best-of-K RFS from N >= K samples per scene, without bias (DIAL §4.3, Figure 3).

Drawing K of a scene's N scored samples without replacement, the expected maximum is the U-statistic over the
order statistics s_(1) <= ... <= s_(N):

    E[max_K] = Σ_{i=K}^{N} C(i − 1, K − 1) / C(N, K) · s_(i)

(every K-subset counted once; no random draw). For the equal-budget pooling over intents (K = C·n, n per intent)
the per-intent maxima are independent, so the pooled CDF is the product of the per-intent estimated CDFs
F_c(s) = C(#{j: s_cj <= s}, n) / C(N_c, n), and E[max] = Σ_s s·(F(s) − F(s⁻)) over the distinct scores.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch


def _f64(x: float) -> torch.Tensor:
    return torch.tensor(float(x), dtype=torch.float64)


def _log_binom(n: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
    return torch.lgamma(n + 1) - torch.lgamma(k + 1) - torch.lgamma(n - k + 1)


def expected_best_of_k(scores: torch.Tensor, k: int) -> torch.Tensor:
    """Per-scene E[max of k of the N samples] for scores [F, N] → [F] (float64)."""
    f, n = scores.shape
    if not 1 <= k <= n:
        raise ValueError(f"k must be in 1 … N={n}, got {k}")
    s = scores.double().sort(dim=-1).values
    i = torch.arange(1, n + 1, dtype=torch.float64)
    w = torch.zeros(n, dtype=torch.float64)
    valid = i >= k
    w[valid] = torch.exp(_log_binom(i[valid] - 1, _f64(k - 1)) - _log_binom(_f64(n), _f64(k)))
    return (s * w).sum(-1)


def best_of_k_curve(scores: torch.Tensor, ks: Sequence[int]) -> list[float]:
    """Mean over scenes of :func:`expected_best_of_k` for each k in ``ks`` (k <= N)."""
    return [float(expected_best_of_k(scores, k).mean()) for k in ks]


def paired_margin(a: torch.Tensor, b: torch.Tensor | float) -> tuple[float, float]:
    """Mean over scenes of ``a − b`` and its standard error ``std(a − b) / sqrt(F)`` (sample std; the same scenes
    on both sides, so scene difficulty cancels). ``b`` may be a per-scene tensor [F] or a number."""
    d = (a.double() - (b.double() if isinstance(b, torch.Tensor) else float(b))).reshape(-1)
    se = float(d.std() / d.numel() ** 0.5) if d.numel() > 1 else float("nan")
    return float(d.mean()), se


def expected_best_pooled(scores: torch.Tensor, n_per_group: int) -> torch.Tensor:
    """E[max] when n samples are drawn from each of C groups: scores [F, C, N_c] → [F] (float64)."""
    f, c, n = scores.shape
    if not 1 <= n_per_group <= n:
        raise ValueError(f"n_per_group must be in 1 … {n}, got {n_per_group}")
    s = scores.double()
    values = s.reshape(f, -1).sort(dim=-1).values  # candidate thresholds [F, C·N]
    below = (s.unsqueeze(-1) <= values[:, None, None, :]).sum(dim=2).double()  # [F, C, V]
    log_den = _log_binom(_f64(n), _f64(n_per_group))
    ok = below >= n_per_group
    log_f = torch.where(ok, _log_binom(below, _f64(n_per_group)) - log_den, torch.full_like(below, -torch.inf))
    cdf = torch.exp(log_f.sum(dim=1))  # [F, V] pooled P(max <= v)
    prev = torch.cat([torch.zeros(f, 1, dtype=torch.float64), cdf[:, :-1]], dim=1)
    return (values * (cdf - prev)).sum(-1)
