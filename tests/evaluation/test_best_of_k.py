"""The unbiased best-of-K estimators (dial_trl.evaluation.best_of_k) against brute force, and paired margins."""

import itertools
import math

import pytest
import torch

from dial_trl.evaluation.best_of_k import best_of_k_curve, expected_best_of_k, expected_best_pooled, paired_margin


def brute_best_of_k(row, k):
    subsets = list(itertools.combinations(row, k))
    return sum(max(s) for s in subsets) / len(subsets)


def test_best_of_k_equals_the_mean_over_all_subsets():
    g = torch.Generator().manual_seed(0)
    scores = torch.randint(0, 11, (5, 7), generator=g).double()  # ties included
    for k in range(1, 8):
        got = expected_best_of_k(scores, k)
        want = torch.tensor([brute_best_of_k(r.tolist(), k) for r in scores], dtype=torch.float64)
        assert torch.allclose(got, want, atol=1e-9), k


def test_best_of_k_endpoints_and_monotonicity():
    scores = torch.rand(10, 32, dtype=torch.float64) * 10
    assert torch.allclose(expected_best_of_k(scores, 1), scores.mean(-1))
    assert torch.allclose(expected_best_of_k(scores, 32), scores.max(-1).values)
    curve = best_of_k_curve(scores, [1, 2, 4, 8, 16, 32])
    assert all(a <= b + 1e-12 for a, b in zip(curve, curve[1:], strict=False))
    with pytest.raises(ValueError):
        expected_best_of_k(scores, 33)


def test_pooled_best_equals_brute_force_over_per_group_subsets():
    g = torch.Generator().manual_seed(1)
    scores = torch.randint(0, 6, (3, 3, 4), generator=g).double()  # F=3, C=3 groups of 4
    for n in (1, 2, 4):
        got = expected_best_pooled(scores, n)
        for f in range(3):
            per_group = [list(itertools.combinations(scores[f, c].tolist(), n)) for c in range(3)]
            total = count = 0
            for combo in itertools.product(*per_group):
                total += max(max(s) for s in combo)
                count += 1
            assert got[f].item() == pytest.approx(total / count, abs=1e-9), (n, f)


def test_pooled_with_one_group_reduces_to_best_of_k():
    scores = torch.rand(4, 1, 9, dtype=torch.float64)
    assert torch.allclose(expected_best_pooled(scores, 3), expected_best_of_k(scores[:, 0], 3))
    assert math.isfinite(float(expected_best_pooled(scores, 9).sum()))


def test_paired_margin_is_the_mean_difference_and_its_standard_error():
    a = torch.tensor([8.0, 9.0, 10.0, 11.0])
    b = torch.tensor([8.0, 8.0, 8.0, 8.0])
    # differences 0, 1, 2, 3: mean 1.5, sample std sqrt(5/3) = 1.2910, SE = 1.2910 / 2
    assert paired_margin(a, b) == pytest.approx((1.5, (5 / 3) ** 0.5 / 2))
    assert paired_margin(a, 8.0) == pytest.approx(paired_margin(a, b))
    assert math.isnan(paired_margin(torch.tensor([1.0]), 0.0)[1])
