"""The policy network (dial_trl/policy/model.py): the time features, the shapes of the prefix, velocity and intent
logits, each scene decoded on its own, the NULL intent as a conditioning of its own (DIAL §3.1), and the
attention-kernel names."""

import math

import pytest
import torch
from tensordict import TensorDict

from dial_trl import keys
from dial_trl.intents import NULL_INTENT, NUM_INTENTS
from dial_trl.policy.model import FlowPolicy, check_kernels, sinusoidal_embedding
from dial_trl.policy.normalizer import Normalizer


def tiny_policy(conditioning: str = "additive") -> FlowPolicy:
    torch.manual_seed(0)
    return FlowPolicy(Normalizer.identity(), dim=32, encoder_depth=1, head_depth=1, heads=2, conditioning=conditioning)


def obs_td(batch: tuple[int, ...]) -> TensorDict:
    g = torch.Generator().manual_seed(0)
    return TensorDict(
        {
            keys.STATE: torch.randn(*batch, 16, 6, generator=g),
            keys.INIT_SPEED: torch.rand(*batch, 1, generator=g) * 20,
            keys.ROUTE: torch.randint(0, 4, (*batch, 1), generator=g),
            keys.BEV: torch.randint(0, 256, (*batch, 3, 64, 64), generator=g, dtype=torch.uint8),
        },
        batch_size=batch,
    )


def test_time_features_by_hand():
    """dim 4, max_period 100: frequencies 1 and 1/10, angles 2π · 100 · t · f / 2 = 100 π t f."""
    t = torch.tensor([0.0, 0.01, 0.02])
    emb = sinusoidal_embedding(t, 4)
    angles = torch.tensor([[100 * math.pi * x * f for f in (1.0, 0.1)] for x in t.tolist()])
    assert torch.allclose(emb, torch.cat([angles.sin(), angles.cos()], dim=-1), atol=1e-6)
    assert emb[0].tolist() == [0.0, 0.0, 1.0, 1.0]


@pytest.mark.parametrize("conditioning", ["additive", "adaln"])
def test_shapes_and_each_scene_decoded_on_its_own(conditioning):
    policy = tiny_policy(conditioning).eval()
    obs = obs_td((3,))
    prefix = policy.encode(obs)
    assert prefix.shape[0] == 3 and prefix.shape[-1] == 32
    x, t = torch.randn(3, keys.FUTURE_STEPS, keys.WAYPOINT_DIM), torch.rand(3)
    intent = torch.tensor([0, 3, NULL_INTENT])
    v = policy.velocity(prefix, x, t, intent)
    assert v.shape == (3, 20, 2)
    assert policy.intent_logits(prefix).shape == (3, NUM_INTENTS)
    with torch.no_grad():  # scene 1 alone gives its own row of the batch
        alone = policy.velocity(policy.encode(obs[1:2]), x[1:2], t[1:2], intent[1:2])
    assert torch.allclose(alone, v[1:2], atol=1e-5)


def test_the_null_intent_is_a_conditioning_of_its_own():
    """CFG needs a NULL branch apart from every intent: the same scene, noise and time give another velocity under
    NULL than under each of the eight intents, and the eight differ from one another."""
    policy = tiny_policy().eval()
    with torch.no_grad():
        torch.nn.init.normal_(policy.head.intent.weight)  # a trained model's table is not all alike
        obs = obs_td((1,)).expand(NUM_INTENTS + 1)
        prefix = policy.encode(obs)
        x = torch.randn(1, 20, 2).expand(NUM_INTENTS + 1, 20, 2)
        v = policy.velocity(prefix, x, torch.full((NUM_INTENTS + 1,), 0.5), torch.arange(NUM_INTENTS + 1))
    diffs = (v[:, None] - v[None]).abs().amax(dim=(-1, -2))
    assert (diffs + torch.eye(NUM_INTENTS + 1) > 1e-6).all()


def test_kernel_names_are_checked():
    assert check_kernels("exact") == "exact"
    with pytest.raises(ValueError, match="kernels must be one of"):
        check_kernels("fast")
