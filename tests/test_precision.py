"""bf16 autocast of the network with every probability in fp32 (dial_trl/precision.py), on CPU."""

import pytest
import torch
from tensordict.nn import InteractionType, set_interaction_type

from dial_trl import keys
from dial_trl.objectives.grpo import MultiIntentGRPOLoss
from dial_trl.policy.actor import IntentFlowActor
from dial_trl.precision import autocast

from .policy.test_actor import obs_td, tiny_policy


def _obs(td):
    return {k: td.get(k) for k in tiny_policy().observation_keys}


def test_bf16_runs_the_network_in_bf16_and_returns_float32():
    fp32, bf16 = tiny_policy(), tiny_policy().set_precision("bf16")
    obs = _obs(obs_td((6,)))
    p32, p16 = fp32.encode(obs), bf16.encode(obs)
    assert p16.dtype == torch.float32
    assert not torch.equal(p32, p16)  # it did run in bf16 ...
    assert torch.allclose(p32, p16, rtol=0.05, atol=0.05)  # ... to bf16's ~3 significant digits
    x, t, c = torch.randn(6, 20, 2), torch.rand(6), torch.randint(0, 9, (6,))
    v32, v16 = fp32.velocity(p32, x, t, c), bf16.velocity(p32, x, t, c)
    assert v16.dtype == torch.float32 and not torch.equal(v32, v16)
    assert bf16.intent_logits(p32).dtype == torch.float32
    # and what bf16 does is autocast: the same numbers as the module under torch.autocast, cast back
    with autocast("cpu", "bf16"):
        ref = fp32.encoder(obs).float()
    assert torch.equal(ref, p16)


def test_fp32_is_the_untouched_network():
    a, b = tiny_policy(), tiny_policy().set_precision("fp32")
    obs = _obs(obs_td((3,)))
    assert torch.equal(a.encoder(obs), b.encode(obs))
    with pytest.raises(ValueError, match="one of"):
        a.set_precision("fp16")


@pytest.mark.parametrize("cfg_weight", [1.0, 1.5])
def test_bf16_log_probs_are_float32_and_replay_holds(cfg_weight):
    """Sampling (one step at a time) and replay (all steps in one batch) under bf16: the stored path
    log-probs are float32 and the replayed ones match them (measured: 0 on this CPU; the test allows 1e-3 on a
    path log-prob of ~|70|), so the GRPO ratio starts at 1 and the loss and k3 term are float32."""
    policy = tiny_policy().set_precision("bf16")
    actor = IntentFlowActor(policy, "cps", noise_level=0.5, num_steps=6, cfg_weight=cfg_weight, share_prefix=True)
    td = obs_td((3, 1), seed=1).expand(3, 4).clone()  # [scenes, K]: each group shares its scene (share_prefix)
    td.set(keys.GROUP_ID, torch.arange(3)[:, None].expand(3, 4).clone())
    with set_interaction_type(InteractionType.RANDOM):
        td = actor(td, generator=torch.Generator().manual_seed(0))
    stored = td.get(keys.ACTION_LOG_PROB)
    assert stored.dtype == torch.float32 and td.get(keys.STEP_LOG_PROB).dtype == torch.float32
    replayed = actor.get_dist(td).log_prob(td.get(keys.ACTION))
    assert replayed.dtype == torch.float32
    assert (replayed - stored).abs().max().item() <= 1e-3
    td.set(("next", keys.REWARD), torch.randn(3, 4, 1))
    out = MultiIntentGRPOLoss(actor, kl_to_ref_coeff=0.002)(td)
    assert out["loss_objective"].dtype == torch.float32 and out["loss_kl_to_ref"].dtype == torch.float32
    assert out["ratio_mean"].item() == pytest.approx(1.0, abs=1e-3)
    (out["loss_objective"] + out["loss_kl_to_ref"]).backward()
    assert all(p.grad is None or p.grad.dtype == torch.float32 for p in policy.parameters())
