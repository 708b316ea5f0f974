"""The flow head's attention and modulation kernels (dial_trl.policy.model.multihead_attention).

``exact`` must reproduce PyTorch's ``nn.MultiheadAttention`` — outputs and every gradient — bit for bit, because
committed runs, the evaluation cache and the resume tests are defined on those numbers; ``fused`` must agree with
it to float rounding and keep the replay check. The reference here is the adaLN block as it was written before
the kernels existed: the module calls themselves.
"""

import contextlib

import pytest
import torch
from tensordict.nn import InteractionType, set_interaction_type

from dial_trl import keys
from dial_trl.policy.actor import IntentFlowActor
from dial_trl.policy.model import AdaLNBlock, FlowPolicy, multihead_attention

from .test_actor import obs_td, tiny_policy


def reference_block(block: AdaLNBlock, h, cond, prefix):
    """AdaLNBlock.forward with nn.MultiheadAttention called directly (the pre-kernel code, the slow reference)."""
    mods = block.modulation(cond).unsqueeze(1).chunk(9, dim=-1)
    subs = (
        lambda z: block.self_attn(z, z, z, need_weights=False)[0],
        lambda z: block.cross_attn(z, prefix, prefix, need_weights=False)[0],
        block.mlp,
    )
    for i, f in enumerate(subs):
        shift, scale, gate = mods[3 * i : 3 * i + 3]
        h = h + gate * f(block.norms[i](h) * (1 + scale) + shift)
    return h


def _block_and_inputs(rows=96, dim=64, heads=4, prefix_len=7, seed=0):
    torch.manual_seed(seed)
    block = AdaLNBlock(dim, heads)
    torch.nn.init.normal_(block.modulation[1].weight, std=0.05)  # adaLN-Zero starts at zero: make it act
    torch.nn.init.normal_(block.modulation[1].bias, std=0.05)
    h = torch.randn(rows, 20, dim, requires_grad=True)
    cond = torch.randn(rows, dim, requires_grad=True)
    prefix = torch.randn(rows, prefix_len, dim, requires_grad=True)
    return block, (h, cond, prefix)


def _run(block, inputs, forward, *, grad: bool):
    """(output, input gradients, parameter gradients) of a weighted sum of the block's output."""
    for p in block.parameters():
        p.grad = None
    for x in inputs:
        x.grad = None
    with contextlib.nullcontext() if grad else torch.no_grad():
        out = forward(block, *inputs)
    if not grad:
        return out, [], []
    weights = torch.linspace(-1, 1, out.numel()).reshape(out.shape)
    (out * weights).sum().backward()
    return out.detach(), [x.grad.clone() for x in inputs], [p.grad.clone() for p in block.parameters()]


@pytest.mark.parametrize("training", [True, False])
@pytest.mark.parametrize("grad", [True, False])
def test_exact_kernels_reproduce_multihead_attention_bit_for_bit(training, grad):
    block, inputs = _block_and_inputs()
    block.train(training)
    ref = _run(block, inputs, reference_block, grad=grad)
    got = _run(block, inputs, AdaLNBlock.forward, grad=grad)
    assert torch.equal(ref[0], got[0])
    assert all(torch.equal(a, b) for a, b in zip(ref[1], got[1], strict=True))  # h, cond, prefix
    names = [n for n, _ in block.named_parameters()] if grad else []
    for name, a, b in zip(names, ref[2], got[2], strict=True):
        assert torch.equal(a, b), name  # in_proj_bias of the cross-attention is the sensitive one


def test_exact_attention_alone_matches_the_module_for_self_and_cross_attention():
    torch.manual_seed(1)
    attn = torch.nn.MultiheadAttention(32, 4, batch_first=True)
    q = torch.randn(40, 20, 32, requires_grad=True)
    kv = torch.randn(40, 9, 32, requires_grad=True)
    for key in (q, kv):
        a = attn(q, key, key, need_weights=False)[0]
        b = multihead_attention(attn, q, key)
        assert torch.equal(a, b) and a.stride() == b.stride()


def test_fused_kernels_agree_to_rounding_and_take_the_fused_path(monkeypatch):
    """Fused and exact agree to float rounding. Whether they differ at all depends on the CPU (with FMA units
    addcmul rounds once where mul + add round twice; under ATEN_CPU_CAPABILITY=default they can be bit-equal),
    so the fused path is checked by what it calls, not by a difference."""
    block, inputs = _block_and_inputs()
    calls = []
    addcmul = torch.addcmul

    def counted(*args, **kwargs):
        calls.append(1)
        return addcmul(*args, **kwargs)

    monkeypatch.setattr(torch, "addcmul", counted)
    ref = _run(block, inputs, reference_block, grad=True)
    assert calls == []
    block.kernels = "fused"
    got = _run(block, inputs, AdaLNBlock.forward, grad=True)
    assert len(calls) >= 2  # both multiply-adds of every block go through addcmul
    torch.testing.assert_close(got[0], ref[0], rtol=1e-5, atol=1e-5)
    for a, b in zip(ref[1] + ref[2], got[1] + got[2], strict=True):
        torch.testing.assert_close(b, a, rtol=1e-4, atol=1e-5)


def test_fused_rollouts_replay_to_their_stored_log_probs():
    """The replay check (ratio = 1 before the first update) under fused kernels, guided and unguided."""
    torch.manual_seed(0)
    policy = FlowPolicy(tiny_policy().normalizer, dim=32, encoder_depth=1, head_depth=2, heads=2, conditioning="adaln")
    for block in policy.head.blocks:
        torch.nn.init.normal_(block.modulation[1].weight, std=0.05)
    policy.set_kernels("fused")
    assert policy.kernels == "fused"
    for w in (1.0, 1.5):
        actor = IntentFlowActor(policy, "cps", noise_level=0.5, num_steps=6, cfg_weight=w, share_prefix=True)
        td = obs_td((3, 1), seed=2).expand(3, 4).clone()  # [scenes, K]: each group shares its scene
        td[keys.INTENT] = torch.randint(0, 8, (3, 4, 1), generator=torch.Generator().manual_seed(2))
        with set_interaction_type(InteractionType.RANDOM):
            td = actor(td, generator=torch.Generator().manual_seed(0))
        replayed = actor.get_dist(td).log_prob(td.get(keys.ACTION))
        assert (replayed - td.get(keys.ACTION_LOG_PROB)).abs().max().item() <= 1e-5


def test_kernels_are_validated_and_the_additive_head_ignores_them():
    policy = tiny_policy()  # additive conditioning: no adaLN blocks
    assert policy.set_kernels("fused").kernels == "exact"
    with pytest.raises(ValueError, match="kernels must be one of"):
        policy.set_kernels("fast")
    attn = torch.nn.MultiheadAttention(8, 2, batch_first=True)
    with pytest.raises(ValueError, match="kernels must be one of"):
        multihead_attention(attn, torch.randn(2, 3, 8), torch.randn(2, 3, 8), kernels="fast")
