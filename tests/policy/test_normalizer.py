"""Normalisation statistics of actions and ego states (dial_trl/policy/normalizer.py), by hand."""

import pytest
import torch

from dial_trl import keys
from dial_trl.policy.normalizer import MIN_STD, Normalizer


def test_fitted_statistics_and_the_guarded_std():
    actions = torch.zeros(3, keys.FUTURE_STEPS, keys.WAYPOINT_DIM)
    actions[:, :, 0] = torch.tensor([1.0, 2.0, 3.0])[:, None]  # x: mean 2, sample std 1
    actions[:, :, 1] = torch.tensor([5.0, 5.0, 5.0 + MIN_STD / 10])[:, None]  # y: near-constant, std kept at 1
    states = torch.zeros(3, keys.PAST_STEPS, keys.STATE_DIM)
    speed = torch.tensor([2.0, 4.0, 6.0])
    n = Normalizer.fit(actions, states, speed)
    assert torch.allclose(n.action_mean[:, 0], torch.full((keys.FUTURE_STEPS,), 2.0))
    assert torch.allclose(n.action_std[:, 0], torch.ones(keys.FUTURE_STEPS))
    assert torch.equal(n.action_std[:, 1], torch.ones(keys.FUTURE_STEPS))  # guarded, not ~3e-3
    assert torch.equal(n.state_std, torch.ones_like(n.state_std))  # the origin-only state: centred, not scaled
    assert n.speed_mean.item() == pytest.approx(4.0) and n.speed_std.item() == pytest.approx(2.0)
    x = torch.randn(4, keys.FUTURE_STEPS, keys.WAYPOINT_DIM)
    torch.testing.assert_close(n.denormalize_action(n.normalize_action(x)), x)
    assert torch.allclose(n.normalize_speed(torch.tensor([8.0])), torch.tensor([2.0]))
    assert set(dict(n.named_buffers())) >= {"action_mean", "action_std", "speed_mean"}  # saved with the policy
    with pytest.raises(ValueError, match="two frames"):
        Normalizer.fit(actions[:1], states[:1], speed[:1])
