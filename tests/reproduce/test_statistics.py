"""Intervals for few seeds on shared scenes (dial_trl/reproduce/statistics.py)."""

import math

import pytest
import torch

from dial_trl.reproduce.statistics import seeds_scenes_bootstrap, t_cdf, t_interval, t_quantile


@pytest.mark.parametrize(
    ("df", "q975"),  # two-sided 95% critical values of Student's t, from the standard printed tables
    [(1, 12.7062), (2, 4.3027), (3, 3.1824), (4, 2.7764), (9, 2.2622), (29, 2.0452), (99, 1.9842)],
)
def test_t_quantiles_match_the_tables(df, q975):
    assert t_quantile(0.975, df) == pytest.approx(q975, abs=1e-4)
    assert t_quantile(0.025, df) == pytest.approx(-q975, abs=1e-4)
    assert t_cdf(q975, df) == pytest.approx(0.975, abs=1e-5)


def test_t_interval_by_hand():
    # values 1, 2, 3: mean 2, sample sd 1, half-width t(0.975, 2) / sqrt(3)
    ti = t_interval([1.0, 2.0, 3.0])
    assert ti["mean"] == 2.0 and ti["sd"] == pytest.approx(1.0) and ti["n"] == 3
    assert ti["half_width"] == pytest.approx(4.302653 / math.sqrt(3), abs=1e-5)
    assert (ti["low"], ti["high"]) == pytest.approx((2 - ti["half_width"], 2 + ti["half_width"]))
    assert math.isnan(t_interval([5.0])["half_width"])
    with pytest.raises(ValueError):
        t_interval([])


def test_the_two_way_bootstrap_carries_seed_and_scene_noise():
    """For an additive table m[s, j] = a_s + b_j the resampled grand mean is mean(a*) + mean(b*), whose variance is
    var(a)/S + var(b)/N (population variances): the interval's width must match 2 * 1.96 of its root."""
    g = torch.Generator().manual_seed(1)
    a, b = torch.randn(5, generator=g, dtype=torch.float64), 3 * torch.randn(300, generator=g, dtype=torch.float64)
    table = a[:, None] + b[None, :]
    out = seeds_scenes_bootstrap(table, draws=20_000, seed=0)
    sd = math.sqrt(a.var(unbiased=False) / 5 + b.var(unbiased=False) / 300)
    assert out["high"] - out["low"] == pytest.approx(2 * 1.96 * sd, rel=0.1)
    assert out["mean"] == pytest.approx(float(table.mean()))
    scenes_only = seeds_scenes_bootstrap(torch.zeros(5, 1) + b[None, :], draws=20_000)
    assert scenes_only["high"] - scenes_only["low"] == pytest.approx(
        2 * 1.96 * math.sqrt(b.var(unbiased=False) / 300), rel=0.1
    )
    const = seeds_scenes_bootstrap(torch.full((3, 4), 0.5), draws=100)
    assert const["low"] == const["high"] == 0.5
    assert seeds_scenes_bootstrap(table, draws=500, seed=3) == seeds_scenes_bootstrap(table, draws=500, seed=3)
    with pytest.raises(ValueError, match="seeds, scenes"):
        seeds_scenes_bootstrap(torch.zeros(4))
