"""The intent-adaptive CFG weight (dial_trl.policy.guidance) and per-row guidance through the samplers and the
deployment decode, against hand computations and per-weight reference decodes."""

import pytest
import torch

from dial_trl import flow_time, keys
from dial_trl.intents import NULL_INTENT, NUM_INTENTS
from dial_trl.policy.deployment import deploy, ode_decode
from dial_trl.policy.guidance import adaptive_cfg_weight
from dial_trl.policy.model import FlowPolicy
from dial_trl.policy.normalizer import Normalizer
from dial_trl.policy.samplers import guided_velocity, replay_step_log_prob, sample_chain


def test_adaptive_weight_by_hand():
    p = torch.tensor([[0.5, 0.25, 0.125, 0.125, 0, 0, 0, 0], [0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.3]])
    logits = torch.where(p > 0, p.log(), torch.full_like(p, -torch.inf))
    intents = torch.tensor([[0, 1, 4, NULL_INTENT], [7, 0, 3, 7]])
    w = adaptive_cfg_weight(logits, intents, 1.5, 2.0)
    want = torch.tensor([[1.5, 1.5 + 2 * 0.25, 1.5 + 2 * 0.5, 1.5], [1.5, 1.5 + 2 * 0.2, 1.5 + 2 * 0.2, 1.5]])
    assert torch.allclose(w, want, atol=1e-6)
    # the classifier's top intent gets exactly w: not 1.5 + a tiny number
    assert float(w[0, 0]) == 1.5 and float(w[1, 0]) == 1.5
    assert torch.equal(adaptive_cfg_weight(logits, intents, 1.5, 0.0), torch.full((2, 4), 1.5))


@pytest.mark.parametrize(
    "logits, intents, slope, match",
    [
        (torch.zeros(2, NUM_INTENTS), torch.zeros(2, 1, dtype=torch.long), -0.5, "slope"),
        (torch.zeros(2, NUM_INTENTS), torch.zeros(2, 1, dtype=torch.long), float("nan"), "slope"),
        (torch.zeros(2, 5), torch.zeros(2, 1, dtype=torch.long), 1.0, "logits"),
        (torch.zeros(2, NUM_INTENTS), torch.zeros(3, 1, dtype=torch.long), 1.0, "intents"),
        (torch.zeros(2, NUM_INTENTS), torch.full((2, 1), 9), 1.0, "intents"),
    ],
)
def test_bad_input_is_refused(logits, intents, slope, match):
    with pytest.raises(ValueError, match=match):
        adaptive_cfg_weight(logits, intents, 1.5, slope)


def velocity_stub(x, t, intent, group):
    """v = x · (1 + intent) + t: the conditional and NULL branches differ by x · (intent − NULL)."""
    return x * (1.0 + intent.float())[:, None, None] + t[:, None, None]


def test_per_row_weights_guide_each_row_with_its_own_weight():
    torch.manual_seed(0)
    x, t = torch.randn(3, 20, 2), torch.rand(3)
    intent, group = torch.tensor([0, 2, 5]), torch.zeros(3, dtype=torch.long)
    w = torch.tensor([1.0, 1.5, 3.0])
    got = guided_velocity(velocity_stub, x, t, intent, group, cfg_weight=w, null_intent=NULL_INTENT)
    v_null = velocity_stub(x, t, torch.full((3,), NULL_INTENT), group)
    for i in range(3):
        v_c = velocity_stub(x[i : i + 1], t[i : i + 1], intent[i : i + 1], group[:1])
        assert torch.allclose(got[i], (v_null[i] + float(w[i]) * (v_c[0] - v_null[i])), atol=1e-6)
    with pytest.raises(ValueError, match="per-row"):
        guided_velocity(velocity_stub, x, t, intent, group, cfg_weight=w[:2], null_intent=NULL_INTENT)


def test_a_stored_chain_replays_with_its_per_row_weights():
    torch.manual_seed(1)
    times = flow_time.time_grid(4)
    intent, group, w = torch.tensor([1, 3]), torch.zeros(2, dtype=torch.long), torch.tensor([1.2, 2.5])
    g = torch.Generator().manual_seed(0)
    chain, lp = sample_chain(
        velocity_stub,
        torch.randn(2, 20, 2),
        intent,
        group,
        times=times,
        sampler="cps",
        noise_level=0.5,
        cfg_weight=w,
        generator=g,
    )
    again = replay_step_log_prob(
        velocity_stub, chain, intent, group, times=times, sampler="cps", noise_level=0.5, cfg_weight=w
    )
    assert torch.allclose(again, lp, atol=1e-5)
    wrong = replay_step_log_prob(
        velocity_stub, chain, intent, group, times=times, sampler="cps", noise_level=0.5, cfg_weight=1.5
    )
    assert not torch.allclose(wrong, lp, atol=1e-3)


def tiny_policy():
    torch.manual_seed(0)
    return FlowPolicy(
        Normalizer.identity(), image_keys=(), dim=16, encoder_depth=1, head_depth=1, heads=2, conditioning="adaln"
    )


def tiny_obs(n):
    g = torch.Generator().manual_seed(2)
    return {
        keys.STATE: torch.randn(n, keys.PAST_STEPS, keys.STATE_DIM, generator=g),
        keys.INIT_SPEED: torch.rand(n, 1, generator=g) * 20,
        keys.ROUTE: torch.randint(0, 4, (n, 1), generator=g),
    }


def test_ode_decode_with_per_decode_weights_matches_one_decode_per_weight():
    policy, obs = tiny_policy(), tiny_obs(3)
    intents = torch.tensor([[0, 4], [2, 2], [7, 1]])
    w = torch.tensor([[1.5, 2.0], [1.0, 3.0], [1.5, 1.5]])
    got = ode_decode(policy, obs, intents, cfg_weight=w, num_steps=3)
    for i in range(3):
        for k in range(2):
            one = ode_decode(
                policy,
                {kk: v[i : i + 1] for kk, v in obs.items()},
                intents[i : i + 1, k : k + 1],
                cfg_weight=float(w[i, k]),
                num_steps=3,
            )
            assert torch.allclose(got[i, k], one[0, 0], atol=1e-5)
    same = ode_decode(policy, obs, intents, cfg_weight=torch.full((3, 2), 2.0), num_steps=3)
    assert torch.equal(same, ode_decode(policy, obs, intents, cfg_weight=2.0, num_steps=3))


def test_deploy_with_a_slope_changes_requested_decodes_only():
    policy, obs = tiny_policy(), tiny_obs(4)
    plain = deploy(policy, obs, cfg_weight=1.5, num_steps=3)
    sloped = deploy(policy, obs, cfg_weight=1.5, num_steps=3, cfg_slope=2.0)
    assert torch.equal(plain.trajectory, sloped.trajectory)  # the classifier's own intent: w exactly
    asked = torch.tensor([3, 5, 0, 6])
    got = deploy(policy, obs, cfg_weight=1.5, num_steps=3, intent=asked, cfg_slope=2.0)
    w = adaptive_cfg_weight(plain.logits, asked[:, None], 1.5, 2.0)
    want = ode_decode(policy, obs, asked[:, None], cfg_weight=w, num_steps=3)[:, 0]
    assert torch.equal(got.trajectory, want)
    assert not torch.allclose(got.trajectory, deploy(policy, obs, cfg_weight=1.5, num_steps=3, intent=asked).trajectory)


def test_adaptive_rollouts_store_each_samples_weight_and_replay_with_it():
    """IntentFlowActor(cfg_slope=α) on a [scenes, K] batch: each sample's stored weight is the rule's, computed
    here from the classifier on its scene; the replay reproduces the stored path log-probs, and replaying with
    one weight for all instead does not."""
    from tensordict import TensorDict

    from dial_trl.policy.actor import IntentFlowActor, check_replay

    policy = tiny_policy()
    torch.manual_seed(3)
    scenes, k = 3, 4
    obs = tiny_obs(scenes)
    td = TensorDict(
        {key: v[:, None].expand(scenes, k, *v.shape[1:]).clone() for key, v in obs.items()}, batch_size=[scenes, k]
    )
    td[keys.INTENT] = torch.tensor([[0, 3, 5, 7], [1, 1, 2, 6], [4, 0, 7, NULL_INTENT]])[..., None]
    actor = IntentFlowActor(
        policy, "cps", noise_level=0.5, num_steps=4, cfg_weight=1.0, cfg_slope=2.0, share_prefix=True
    )
    td = actor(td, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        logits = policy.intent_logits(policy.encode(obs))
    want = adaptive_cfg_weight(logits, td[keys.INTENT][..., 0], 1.0, 2.0)
    assert torch.allclose(td[keys.CFG_WEIGHT], want, atol=1e-6)
    assert len(set(td[keys.CFG_WEIGHT].reshape(-1).tolist())) > 2  # the weights differ between samples
    assert check_replay(actor, td, tolerance=1e-5) <= 1e-5
    flat = td.clone()
    flat[keys.CFG_WEIGHT] = torch.full_like(flat[keys.CFG_WEIGHT], float(want.mean()))
    with torch.no_grad():
        assert float((actor.replay_step_log_prob(flat) - td[keys.STEP_LOG_PROB]).abs().max()) > 1e-3
    # slope 0 writes the one fixed weight, as before
    fixed = IntentFlowActor(policy, "cps", noise_level=0.5, num_steps=4, cfg_weight=1.5, share_prefix=True)
    out = fixed(td.clone(), generator=torch.Generator().manual_seed(0))
    assert torch.equal(out[keys.CFG_WEIGHT], torch.full((scenes, k), 1.5))
