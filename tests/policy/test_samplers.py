"""The stochastic samplers and their path log-probabilities (dial_trl/policy/samplers.py), by hand."""

import math

import pytest
import torch

from dial_trl.flow_time import time_grid
from dial_trl.policy.samplers import gaussian_log_prob, replay_step_log_prob, sample_chain, step_mean_std


def test_one_cps_step_by_hand():
    """CPS (flow-sampling spec): x̂0 = x − t v, x̂1 = x + (1 − t) v, mean (1 − t') x̂0 + t' cos(ηπ/2) x̂1, std
    t' sin(ηπ/2). Here x = 1, v = 0.5, t = 0.8, t' = 0.6, η = 0.5: x̂0 = 0.6, x̂1 = 1.1."""
    x, v = torch.ones(1, 1, 1), torch.full((1, 1, 1), 0.5)
    mean, std = step_mean_std("cps", x, torch.tensor([0.8]), torch.tensor([0.6]), v, noise_level=0.5)
    assert float(mean) == pytest.approx(0.4 * 0.6 + 0.6 * math.cos(math.pi / 4) * 1.1, abs=1e-6)
    assert float(std) == pytest.approx(0.6 * math.sin(math.pi / 4), abs=1e-6)
    ode_mean, ode_std = step_mean_std("ode", x, torch.tensor([0.8]), torch.tensor([0.6]), v, noise_level=0.5)
    assert float(ode_mean) == pytest.approx(1.0 - 0.2 * 0.5) and float(ode_std) == 0.0


def test_gaussian_log_prob_matches_torch_distributions():
    g = torch.Generator().manual_seed(0)
    mean, x = torch.randn(3, 20, 2, generator=g), torch.randn(3, 20, 2, generator=g)
    std = torch.tensor([0.3, 0.7, 0.0]).reshape(3, 1, 1)
    lp = gaussian_log_prob(x, mean, std)
    for i in range(2):
        ref = torch.distributions.Normal(mean[i], std[i]).log_prob(x[i]).sum()
        assert float(lp[i]) == pytest.approx(float(ref), rel=1e-5)
    assert float(lp[2]) == 0.0  # a deterministic step is left out of the path log-prob


def test_a_stored_chain_replays_to_its_own_log_probs():
    """A CPS chain under a fixed (scene-dependent, linear) velocity: the stored per-step log-probs equal the
    Gaussian densities recomputed here from the stored states, and equal the batched replay; the last CPS step
    (t' = 0) is deterministic."""
    w_ = torch.tensor(0.7)

    def velocity(x, t, c, g):
        return w_ * x + 0.1 * t.reshape(-1, 1, 1) + 0.05 * c.reshape(-1, 1, 1).float()

    times = time_grid(5)
    g = torch.Generator().manual_seed(1)
    noise = torch.randn(4, 20, 2, generator=g)
    intent, group = torch.tensor([0, 1, 2, 8]), torch.arange(4)
    chain, logp = sample_chain(velocity, noise, intent, group, times=times, sampler="cps", noise_level=0.5, generator=g)
    assert chain.shape == (4, 6, 20, 2) and logp.shape == (4, 5) and torch.equal(logp[:, -1], torch.zeros(4))
    for k in range(5):
        t, tn = times[k].expand(4), times[k + 1].expand(4)
        mean, std = step_mean_std("cps", chain[:, k], t, tn, velocity(chain[:, k], t, intent, group), noise_level=0.5)
        torch.testing.assert_close(logp[:, k], gaussian_log_prob(chain[:, k + 1], mean, std))
    replay = replay_step_log_prob(velocity, chain, intent, group, times=times, sampler="cps", noise_level=0.5)
    torch.testing.assert_close(replay, logp, atol=1e-4, rtol=1e-5)
