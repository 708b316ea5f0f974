"""The deployment decode (dial_trl/policy/deployment.py) against an Euler integration written here."""

import torch

from dial_trl import keys
from dial_trl.envs import synthetic_scenes
from dial_trl.intents import NULL_INTENT
from dial_trl.policy.deployment import deploy, ode_decode
from dial_trl.policy.model import FlowPolicy
from dial_trl.policy.normalizer import Normalizer


def _policy(scenes):
    torch.manual_seed(0)
    norm = Normalizer.fit(scenes[keys.ACTION], scenes[keys.STATE], scenes[keys.INIT_SPEED])
    return FlowPolicy(norm, dim=32, encoder_depth=1, head_depth=1, heads=2).eval()


def _euler(policy, obs, intent, w, steps):
    """x from 0 at t = 1 down to t = 0 with dx = v̂ dt, v̂ = v_null + w (v_c − v_null), in normalised space."""
    with torch.no_grad():
        prefix = policy.encode({k: obs[k] for k in policy.observation_keys})
        n = prefix.shape[0]
        x = torch.zeros(n, keys.FUTURE_STEPS, keys.WAYPOINT_DIM)
        ts = [1.0 - i / steps for i in range(steps + 1)]
        for t, t_next in zip(ts[:-1], ts[1:], strict=True):
            tt = torch.full((n,), t)
            v_c = policy.velocity(prefix, x, tt, intent)
            v_null = policy.velocity(prefix, x, tt, torch.full_like(intent, NULL_INTENT))
            x = x + (t_next - t) * (v_null + w * (v_c - v_null))
        return policy.normalizer.denormalize_action(x)


def test_the_mode_decode_is_the_guided_euler_chain_from_zero():
    scenes = synthetic_scenes(6)
    policy = _policy(scenes)
    intent = torch.arange(6) % 8
    for w in (1.0, 1.5):
        got = ode_decode(policy, scenes, intent[:, None], cfg_weight=w, num_steps=4)[:, 0]
        torch.testing.assert_close(got, _euler(policy, scenes, intent, w, 4), atol=1e-5, rtol=1e-5)


def test_deploy_decodes_the_classifiers_intent_or_null():
    scenes = synthetic_scenes(6)
    policy = _policy(scenes)
    dep = deploy(policy, scenes, cfg_weight=1.5, num_steps=3)
    assert torch.equal(dep.intent, dep.logits.argmax(-1))
    torch.testing.assert_close(dep.trajectory, _euler(policy, scenes, dep.intent, 1.5, 3), atol=1e-5, rtol=1e-5)
    null = deploy(policy, scenes, num_steps=3, unconditional=True)
    assert (null.intent == NULL_INTENT).all()
    expect = _euler(policy, scenes, torch.full((6,), NULL_INTENT), 1.0, 3)
    torch.testing.assert_close(null.trajectory, expect, atol=1e-5, rtol=1e-5)
