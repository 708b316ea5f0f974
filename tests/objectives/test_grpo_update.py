"""dial_trl.objectives.grpo_update: the GRPO update from a TorchRL replay buffer of whole scene groups equals a
plain loop over minibatches of groups (written here), across minibatches, microbatches, zero-spread groups and
ranks."""

import copy

import pytest
import torch

from dial_trl import keys
from dial_trl.collectors import MultiIntentCollector
from dial_trl.envs import SceneBanditEnv
from dial_trl.objectives import MultiIntentGRPOLoss
from dial_trl.objectives.grpo_update import (
    NonFiniteUpdate,
    SceneGroupSampler,
    _minibatch_loss,
    grpo_update,
    scene_group_buffer,
)
from dial_trl.rewards.rfs import make_reward_fn

from .test_grpo import tiny_actor

G, K = 4, 16


def first_group_on_the_floor(pred, raters, scores, init_speed, rater_mask=None):
    r = make_reward_fn("main", floor=False)(pred, raters, scores, init_speed, rater_mask)
    r[0] = 4.0  # scene 0: every sample scores the same, no signal
    return r


@pytest.fixture(scope="module")
def collected(pool):
    actor = tiny_actor()
    env = SceneBanditEnv(pool, G, K, first_group_on_the_floor, image_keys=(keys.BEV,))
    batch = MultiIntentCollector(env, actor, "multi").next()
    with torch.no_grad():  # off the reference, so that ratio and KL carry signal
        for p in actor.parameters():
            p.add_(0.01 * torch.randn_like(p))
    return actor, batch


def trainer(actor, sgd=False):
    actor = copy.deepcopy(actor)
    loss_fn = MultiIntentGRPOLoss(actor, kl_to_ref_coeff=0.5)  # a large beta: the KL term's gradient counts too
    loss_fn.refresh_reference()
    # SGD where gradients are compared up to rounding: Adam's normalised step turns a tiny gradient's rounding into
    # a full step of either sign
    optimizer = torch.optim.SGD(actor.parameters(), lr=1e-2) if sgd else torch.optim.Adam(actor.parameters(), lr=1e-3)
    return actor, loss_fn, optimizer


def reference_loop(actor, batch, minibatches, epochs, seed, sgd=False):
    """The update as a plain loop: a permutation of the groups per pass, chunked; the loss of each minibatch of
    whole groups (advantages computed inside it), no step when all its groups have zero spread."""
    actor, loss_fn, optimizer = trainer(actor, sgd)
    gen = torch.Generator().manual_seed(seed)
    skipped = []
    for _ in range(epochs):
        for mb in torch.randperm(G, generator=gen).chunk(minibatches):
            optimizer.zero_grad(set_to_none=True)
            out = loss_fn(batch[mb])
            skip = float(out["zero_spread_fraction"]) >= 1.0
            if not skip:
                (out["loss_objective"] + out["loss_kl_to_ref"]).backward()
            torch.nn.utils.clip_grad_norm_(actor.parameters(), 1.0)
            if not skip:
                optimizer.step()
            skipped.append(skip)
    return actor, skipped


def library_update(actor, batch, minibatches, epochs, seed, microbatch=0, sgd=False):
    actor, loss_fn, optimizer = trainer(actor, sgd)
    buffer = scene_group_buffer(G, torch.Generator().manual_seed(seed), num_minibatches=minibatches, group_size=K)
    buffer.extend(batch)
    stats = []
    for _ in range(epochs):
        for mb in buffer:
            assert mb.batch_size[1:] == (K,)  # whole groups
            stats.append(grpo_update(loss_fn, optimizer, mb, buffer.sampler.share, microbatch=microbatch))
    return actor, stats


@pytest.mark.parametrize("minibatches", [1, 2, 4])
def test_the_library_update_is_the_plain_loop_bit_for_bit(collected, minibatches):
    actor, batch = collected
    ref, skipped = reference_loop(actor, batch, minibatches, epochs=2, seed=3)
    got, stats = library_update(actor, batch, minibatches, epochs=2, seed=3)
    assert [s["skipped"] == 1.0 for s in stats] == skipped
    if minibatches == 4:
        assert any(skipped)  # scene 0 alone: a minibatch with no signal, no step
    a, b = ref.state_dict(), got.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    moved = max(float((b[k].float() - actor.state_dict()[k].float()).abs().max()) for k in a)
    assert moved > 1e-5  # the update did something


def recording(optimizer):
    """The gradients each step of ``optimizer`` is taken with (a pre-step hook)."""
    seen = []
    optimizer.register_step_pre_hook(
        lambda opt, *_: seen.append(
            [p.grad.clone() for g in opt.param_groups for p in g["params"] if p.grad is not None]
        )
    )
    return seen


@pytest.mark.parametrize("microbatch", [5, 16, 32])
def test_microbatches_give_the_plain_loop_up_to_summation_order(collected, microbatch):
    """Slices of one group (5), one group (16) or two groups (32) per backward pass: every step is taken with the
    plain loop's gradient (summed in another order)."""
    actor, batch = collected
    grads = {}
    for name, run in (
        ("plain", lambda a, lf, opt: reference_steps(a, lf, opt, batch)),
        ("library", lambda a, lf, opt: library_steps(lf, opt, batch, microbatch)),
    ):
        a, loss_fn, optimizer = trainer(actor, sgd=True)
        grads[name] = recording(optimizer)
        run(a, loss_fn, optimizer)
    assert len(grads["plain"]) == len(grads["library"]) >= 1
    for want, got in zip(grads["plain"], grads["library"], strict=True):
        for w, g in zip(want, got, strict=True):
            torch.testing.assert_close(g, w, rtol=1e-3, atol=1e-4 * float(w.abs().max()) + 1e-12)


def reference_steps(actor, loss_fn, optimizer, batch):
    for mb in torch.randperm(G, generator=torch.Generator().manual_seed(5)).chunk(2):
        optimizer.zero_grad(set_to_none=True)
        out = loss_fn(batch[mb])
        if float(out["zero_spread_fraction"]) < 1.0:
            (out["loss_objective"] + out["loss_kl_to_ref"]).backward()
            torch.nn.utils.clip_grad_norm_(actor.parameters(), 1.0)
            optimizer.step()


def library_steps(loss_fn, optimizer, batch, microbatch):
    buffer = scene_group_buffer(G, torch.Generator().manual_seed(5), num_minibatches=2, group_size=K)
    buffer.extend(batch)
    for mb in buffer:
        stats = grpo_update(loss_fn, optimizer, mb, buffer.sampler.share, microbatch=microbatch)
        assert 0.0 <= stats["ESS"] <= 1.0 and stats["ratio_std"] >= 0.0


class TwoRanks:
    """Rank ``rank`` of two whose all-reduces are left out: the test adds the ranks' parts itself."""

    def __init__(self, rank):
        self.rank, self.world_size = rank, 2

    @property
    def enabled(self):
        return True

    def sum(self, metrics):
        return dict(metrics)

    def sum_gradients(self, parameters):
        pass


def test_each_rank_samples_its_groups_of_the_global_minibatch_and_the_gradients_add_up(collected):
    """The global minibatches are the same on both ranks; each rank's groups weighted by their share give, summed,
    the one-process gradient of the minibatch."""
    actor, batch = collected
    actor, loss_fn, _ = trainer(actor)
    samplers = [SceneGroupSampler(2, generator=torch.Generator().manual_seed(7), rank=r, world_size=2) for r in (0, 1)]
    storages = [batch[2 * r : 2 * r + 2] for r in (0, 1)]  # rank r holds groups 2r, 2r + 1
    first = [s.sample(st, 1) for s, st in zip(samplers, storages, strict=True)]
    assert torch.equal(first[0][1]["groups"], first[1][1]["groups"])  # one global minibatch
    groups = first[0][1]["groups"]
    assert torch.equal(groups, torch.randperm(G, generator=torch.Generator().manual_seed(7)).chunk(2)[0])
    total = {}
    for r, (mine, info) in enumerate(first):
        assert torch.equal(2 * r + mine, groups[(groups >= 2 * r) & (groups < 2 * r + 2)])
        assert info["share"] == pytest.approx(mine.numel() / groups.numel())
        actor.zero_grad(set_to_none=True)
        _, loss = _minibatch_loss(loss_fn, storages[r][mine], info["share"], TwoRanks(r), 0)
        if loss is not None:
            loss.backward()
        for n, p in actor.named_parameters():
            if p.grad is not None:
                total[n] = total.get(n, 0) + p.grad
    actor.zero_grad(set_to_none=True)
    out = loss_fn(batch[groups])
    (out["loss_objective"] + out["loss_kl_to_ref"]).backward()
    for n, p in actor.named_parameters():
        if p.grad is not None:
            torch.testing.assert_close(total[n], p.grad, rtol=1e-4, atol=1e-7, msg=n)
    assert all(s.ran_out is False for s in samplers)  # one minibatch of two drawn
    for s, st in zip(samplers, storages, strict=True):
        s.sample(st, 1)
        assert s.ran_out


def test_a_pass_is_one_permutation_and_an_empty_buffer_is_refused(collected):
    _, batch = collected
    buffer = scene_group_buffer(G, torch.Generator().manual_seed(1), num_minibatches=3, group_size=K)
    with pytest.raises(RuntimeError, match="holds no scene group"):
        next(iter(buffer))
    buffer.extend(batch)
    seen = [buffer.sampler.groups.tolist() for _ in buffer]
    # torch.chunk: pieces of ceil(4 / 3) = 2 groups, so two minibatches
    assert len(seen) == 2 and sorted(sum(seen, [])) == list(range(G))
    assert len(list(buffer)) == 2  # the next pass: a new permutation


def test_a_non_finite_loss_steps_nothing(collected):
    actor, batch = collected
    actor, loss_fn, optimizer = trainer(actor)
    bad = batch.clone()
    bad[keys.ACTION_LOG_PROB] = torch.full_like(bad[keys.ACTION_LOG_PROB], float("-inf"))  # ratios overflow
    before = {k: v.clone() for k, v in actor.state_dict().items()}
    buffer = scene_group_buffer(G, torch.Generator().manual_seed(0), num_minibatches=1)
    buffer.extend(bad)
    with pytest.raises(NonFiniteUpdate, match="non-finite loss"):
        grpo_update(loss_fn, optimizer, next(iter(buffer)))
    assert all(torch.equal(v, before[k]) for k, v in actor.state_dict().items())
