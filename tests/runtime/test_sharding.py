"""Cutting a GRPO minibatch: microbatches (gradient accumulation) and torchrun ranks give the one-pass gradient."""

import pytest
import torch

from dial_trl import keys
from dial_trl.collectors import MultiIntentCollector
from dial_trl.envs import SceneBanditEnv
from dial_trl.objectives import MultiIntentGRPOLoss
from dial_trl.rewards.rfs import make_reward_fn
from dial_trl.runtime.distributed import Distributed
from dial_trl.runtime.sharding import accumulate_minibatch, minibatch_loss

from ..objectives.test_grpo import tiny_actor


class SumIsOwn(Distributed):
    """One rank of a two-process job whose all-reduce is left out: the test adds the ranks' gradients itself."""

    def sum(self, values):
        return dict(values)


@pytest.fixture(scope="module")
def grpo_batch(pool):
    actor = tiny_actor()
    env = SceneBanditEnv(pool, 4, 16, make_reward_fn("main", floor=False), image_keys=(keys.BEV,))
    batch = MultiIntentCollector(env, actor, "multi").next()  # [4, 16]: graded rewards, every group has spread
    loss_fn = MultiIntentGRPOLoss(actor, kl_to_ref_coeff=0.5)  # a large beta, so the KL term's gradient counts too
    with torch.no_grad():  # move the weights off the reference, so ratio and KL are not trivially 1 and 0
        for p in actor.parameters():
            p.add_(0.01 * torch.randn_like(p))
    return actor, loss_fn, batch


def gradients(actor, run):
    actor.zero_grad(set_to_none=True)
    out = run()
    return {n: p.grad.clone() for n, p in actor.named_parameters() if p.grad is not None}, out


def assert_same(a, b):
    assert a.keys() == b.keys() and a
    for n in a:
        scale = float(b[n].abs().max())  # round-off of a different summation order, against the gradient's size
        torch.testing.assert_close(a[n], b[n], rtol=1e-3, atol=1e-4 * scale, msg=lambda m, n=n: f"{n}: {m}")


@pytest.mark.parametrize("microbatch", [5, 16, 32, 64])
def test_microbatches_accumulate_the_gradient_of_one_pass(grpo_batch, microbatch):
    """Slices of one group (5: chunks of 5, 5, 5, 1), one group (16), two groups (32) or all (64) per backward
    pass: the accumulated gradient and every output equal one pass over the minibatch."""
    actor, loss_fn, batch = grpo_batch
    groups, one = torch.tensor([2, 0, 3]), Distributed()

    def full():
        out, loss = minibatch_loss(loss_fn, batch, groups, one)
        loss.backward()
        return out

    reference, out_full = gradients(actor, full)
    grads, out = gradients(actor, lambda: accumulate_minibatch(loss_fn, batch, groups, one, microbatch))
    assert_same(grads, reference)
    assert out.keys() == out_full.keys()
    for k in out:
        torch.testing.assert_close(out[k].float(), out_full[k].float(), rtol=1e-4, atol=1e-6, msg=k)
    assert 0.0 < float(out["clip_fraction"]) + float(out["kl_to_ref"])  # the test has signal in both terms
    with pytest.raises(ValueError, match="at least 1 sample"):
        accumulate_minibatch(loss_fn, batch, groups, one, 0)


@pytest.mark.parametrize("microbatch", [0, 8])
def test_two_ranks_gradients_add_up_to_the_one_process_gradient(grpo_batch, microbatch):
    """Each rank holds two of the four groups; the minibatch [2, 0, 3] puts two on rank 1 and one on rank 0. Each
    weights its part by its share, so the sum of the ranks' gradients (the all-reduce) is the one-process one."""
    actor, loss_fn, batch = grpo_batch
    groups = torch.tensor([2, 0, 3])

    def full():
        out, loss = minibatch_loss(loss_fn, batch, groups, Distributed())
        loss.backward()
        return out

    reference, _ = gradients(actor, full)
    total = {}
    for rank in (0, 1):
        dist, local = SumIsOwn(rank=rank, world_size=2), batch[2 * rank : 2 * rank + 2]

        def run(dist=dist, local=local):
            if microbatch:
                return accumulate_minibatch(loss_fn, local, groups, dist, microbatch)
            _, loss = minibatch_loss(loss_fn, local, groups, dist)
            loss.backward()

        grads, _ = gradients(actor, run)
        total = {n: total.get(n, 0) + g for n, g in grads.items()}
    assert_same(total, reference)
