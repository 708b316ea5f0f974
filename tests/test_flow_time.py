"""The flow-matching time convention (dial_trl/flow_time.py), checked against its formulas."""

import pytest
import torch

from dial_trl.flow_time import (
    TIME_ALPHA,
    TIME_BETA,
    TIME_MIN,
    interpolate,
    predicted_data,
    predicted_noise,
    sample_training_time,
    target_velocity,
    time_grid,
)


def test_the_straight_path_and_its_inverses():
    g = torch.Generator().manual_seed(0)
    a, eps = torch.randn(4, 20, 2, generator=g), torch.randn(4, 20, 2, generator=g)
    t = torch.tensor([0.0, 0.25, 0.5, 1.0])
    x = interpolate(a, eps, t)
    assert torch.equal(x[0], a[0]) and torch.equal(x[3], eps[3])  # t = 0 is data, t = 1 is noise
    u = target_velocity(a, eps)
    torch.testing.assert_close(predicted_data(x, t, u), a)  # x - t (eps - a) = a
    torch.testing.assert_close(predicted_noise(x, t, u), eps)  # x + (1 - t)(eps - a) = eps
    assert time_grid(4).tolist() == [1.0, 0.75, 0.5, 0.25, 0.0]
    with pytest.raises(ValueError):
        time_grid(0)


def test_training_times_follow_the_scaled_beta():
    """Beta(1.5, 1) has mean α / (α + β) = 0.6 and variance αβ / ((α + β)² (α + β + 1)) = 0.04; scaled by
    (1 − t_min) and shifted by t_min. Reproducible with a generator."""
    g = torch.Generator().manual_seed(0)
    t = sample_training_time((200_000,), generator=g).double()
    mean = TIME_ALPHA / (TIME_ALPHA + TIME_BETA)
    var = TIME_ALPHA * TIME_BETA / ((TIME_ALPHA + TIME_BETA) ** 2 * (TIME_ALPHA + TIME_BETA + 1))
    assert float(t.mean()) == pytest.approx(mean * (1 - TIME_MIN) + TIME_MIN, abs=3e-3)
    assert float(t.var()) == pytest.approx(var * (1 - TIME_MIN) ** 2, abs=2e-3)
    assert float(t.min()) >= TIME_MIN and float(t.max()) <= 1.0
    again = sample_training_time((5,), generator=torch.Generator().manual_seed(3))
    assert torch.equal(again, sample_training_time((5,), generator=torch.Generator().manual_seed(3)))
