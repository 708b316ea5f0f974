"""Stage 2's loss: group advantages, the clipped path ratio and the k3 path-KL (DIAL §3.4)."""

import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import InteractionType, TensorDictModule, set_interaction_type
from torch import nn
from torchrl.modules import NormalParamExtractor, ProbabilisticActor, TanhNormal

from dial_trl import keys
from dial_trl.collectors.multi_intent import MultiIntentCollector
from dial_trl.envs.scene_bandit import SceneBanditEnv
from dial_trl.objectives.grpo import MultiIntentGRPOLoss, group_relative_advantages, grouped_by_id
from dial_trl.policy.actor import IntentFlowActor, check_replay
from dial_trl.policy.model import FlowPolicy
from dial_trl.policy.normalizer import Normalizer
from dial_trl.rewards.rfs import make_reward_fn


def tiny_actor(**kw):
    torch.manual_seed(0)
    norm = Normalizer(
        action_mean=torch.zeros(20, 2),
        action_std=torch.full((20, 2), 5.0),
        state_mean=torch.zeros(16, 6),
        state_std=torch.ones(16, 6),
        speed_mean=torch.tensor([10.0]),
        speed_std=torch.tensor([5.0]),
    )
    return IntentFlowActor(
        FlowPolicy(norm, dim=32, encoder_depth=1, head_depth=1, heads=2, conditioning="additive"),
        num_steps=4,
        share_prefix=True,
        **kw,
    )


# ---------------------------------------------------------------- advantages
def test_advantages_average_to_zero_per_group_and_have_unit_spread():
    r = torch.randn(5, 16) * 3 + 7
    adv, zero = group_relative_advantages(r)
    assert torch.allclose(adv.mean(-1), torch.zeros(5), atol=1e-5)
    assert torch.allclose(adv.std(-1, unbiased=False), torch.ones(5), atol=1e-4)
    assert not zero.any()


def test_zero_spread_group_gets_exactly_zero_advantage():
    r = torch.tensor([[4.0] * 16, [1.0, 2.0] * 8, [7.3] * 16])
    adv, zero = group_relative_advantages(r)
    assert zero.tolist() == [True, False, True]
    assert (adv[0] == 0).all() and (adv[2] == 0).all()
    assert torch.allclose(adv[1], torch.tensor([-1.0, 1.0] * 8), atol=1e-5)


def test_grouped_by_id_restores_groups_from_a_flat_batch():
    x = torch.arange(12.0)
    gid = torch.tensor([2, 0, 1] * 4)
    g = grouped_by_id(x, gid)
    assert g.shape == (3, 4) and g[0].tolist() == [1.0, 4.0, 7.0, 10.0]


# ---------------------------------------------------------------- the loss on a hand-made batch
class FixedLogProbActor(nn.Module):
    """An 'actor' whose current log-prob is a learnable offset per sample (for hand-checkable losses)."""

    def __init__(self, logp):
        super().__init__()
        self.logp = nn.Parameter(logp.clone())

    def get_dist(self, td):
        actor = self

        class D:
            def log_prob(self, value):
                return actor.logp.reshape(td.batch_size)

        return D()


def hand_batch(old, reward):
    g, k = reward.shape
    return TensorDict(
        {keys.ACTION: torch.zeros(g, k, 20, 2), keys.ACTION_LOG_PROB: old, ("next", keys.REWARD): reward.unsqueeze(-1)},
        batch_size=[g, k],
    )


def test_loss_equals_hand_computation_with_clipping_on_both_sides():
    reward = torch.tensor([[1.0, 2.0, 3.0, 6.0]])
    old = torch.zeros(1, 4)
    new = torch.tensor([[0.5, -0.5, 0.05, -0.05]])  # ratios e^0.5 (clipped high), e^-0.5 (clipped low), ...
    actor = FixedLogProbActor(new)
    loss_fn = MultiIntentGRPOLoss(actor, clip_epsilon=0.2, kl_to_ref_coeff=0.0)
    out = loss_fn(hand_batch(old, reward))
    mean, std = 3.0, math.sqrt(((1 - 3) ** 2 + (2 - 3) ** 2 + 0 + (6 - 3) ** 2) / 4)
    a = [(x - mean) / (std + 1e-6) for x in [1.0, 2.0, 3.0, 6.0]]
    rho = [math.exp(v) for v in [0.5, -0.5, 0.05, -0.05]]
    terms = [min(r * ai, min(max(r, 0.8), 1.2) * ai) for r, ai in zip(rho, a, strict=True)]
    assert float(out["loss_objective"]) == pytest.approx(-sum(terms) / 4, abs=1e-5)
    assert float(out["clip_fraction"]) == pytest.approx(0.5)
    # gradient: zero where the clip is active on the binding side, -(rho*A)/K elsewhere
    out["loss_objective"].backward()
    g = actor.logp.grad[0]
    # d/dlogp of -(1/K) min(rho A, clip(rho) A): -(rho A)/K where the unclipped term is the min, 0 where the
    # clipped one binds (sample 1: rho = 0.61 < 0.8 with A < 0; sample 0: rho = 1.65 with A < 0 keeps its gradient)
    assert g[1] == 0.0 and g[0] != 0.0
    want = [-(r * ai) / 4 if (r * ai) <= (min(max(r, 0.8), 1.2) * ai) else 0.0 for r, ai in zip(rho, a, strict=True)]
    assert torch.allclose(g, torch.tensor(want), atol=1e-5)


def test_k3_is_nonnegative_and_zero_at_the_reference():
    old = torch.zeros(2, 4)
    actor = FixedLogProbActor(torch.zeros(2, 4))
    loss_fn = MultiIntentGRPOLoss(actor, kl_to_ref_coeff=0.002)
    out = loss_fn(hand_batch(old, torch.randn(2, 4)))
    assert float(out["kl_to_ref"]) == 0.0 and float(out["loss_kl_to_ref"]) == 0.0
    with torch.no_grad():
        actor.logp.copy_(torch.randn(2, 4))
    out = loss_fn(hand_batch(old, torch.randn(2, 4)))
    d = -actor.logp.detach()  # reference log-prob is 0, Δ = 0 − logp
    k3 = (torch.exp(d) - d - 1).mean()
    assert float(out["kl_to_ref"]) == pytest.approx(float(k3), rel=1e-5) and float(k3) > 0
    assert float(out["loss_kl_to_ref"]) == pytest.approx(0.002 * float(k3), rel=1e-5)


def test_reference_is_frozen_and_costs_no_optimizer_state():
    actor = tiny_actor()
    loss_fn = MultiIntentGRPOLoss(actor)
    trainable = {id(p) for p in loss_fn.parameters()}
    assert trainable == {id(p) for p in actor.parameters()}
    ref_before = loss_fn.reference_params.clone()
    with torch.no_grad():
        for p in actor.parameters():
            p.add_(1.0)
    assert all(
        torch.equal(a, b)
        for a, b in zip(ref_before.values(True, True), loss_fn.reference_params.values(True, True), strict=True)
    )


@pytest.mark.parametrize("guidance", [{}, {"cfg_weight": 1.5, "cfg_slope": 0.75}], ids=["unguided", "adaptive"])
def test_loss_with_the_flow_actor_ratio_is_one_before_the_update(pool, guidance):
    actor = tiny_actor(**guidance)
    reward = make_reward_fn("main", floor=False)  # graded everywhere, so the groups have spread and a gradient
    env = SceneBanditEnv(pool, num_scenes=2, group_size=16, reward_fn=reward, image_keys=(keys.BEV,))
    batch = MultiIntentCollector(env, actor, "multi", samples_per_intent=2).next()
    out = MultiIntentGRPOLoss(actor)(batch)
    assert float(out["ratio_mean"]) == pytest.approx(1.0, abs=1e-4) and float(out["clip_fraction"]) == 0.0
    assert float(out["kl_to_ref"]) == pytest.approx(0.0, abs=1e-6)
    (out["loss_objective"] + out["loss_kl_to_ref"]).backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in actor.parameters())
    assert check_replay(actor, batch) < 1e-3


def test_loss_works_with_a_plain_gaussian_actor_and_remapped_keys():
    torch.manual_seed(0)
    net = nn.Sequential(nn.Linear(3, 4), NormalParamExtractor())
    module = TensorDictModule(net, in_keys=["obs"], out_keys=["loc", "scale"])
    actor = ProbabilisticActor(
        module, in_keys=["loc", "scale"], out_keys=["act"], distribution_class=TanhNormal, return_log_prob=True
    )
    td = TensorDict({"obs": torch.randn(3, 4, 3)}, batch_size=[3, 4])
    with set_interaction_type(InteractionType.RANDOM), torch.no_grad():
        td = actor(td)
    td["score"] = torch.randn(3, 4)
    loss_fn = MultiIntentGRPOLoss(actor)
    loss_fn.set_keys(action="act", sample_log_prob="act_log_prob", reward="score")
    out = loss_fn(td)
    assert float(out["ratio_mean"]) == pytest.approx(1.0, abs=1e-5)
    out["loss_objective"].backward()
    assert net[0].weight.grad is not None


# ---------------------------------------------------------------- groups whose rewards are all equal
def constant_reward(pred, raters, scores, init_speed, rater_mask=None):
    return torch.full(pred.shape[:2], 4.0)  # every sample on the floor: every group has zero spread


def half_constant_reward(pred, raters, scores, init_speed, rater_mask=None):
    """Scene 0 of each batch on the floor (zero spread); the others graded by the endpoint's distance."""
    r = -pred[..., -1, :].norm(dim=-1)
    r[0] = 4.0
    return r


def test_the_reference_replay_is_the_same_computation_as_the_current_one(pool):
    """At identical weights the k3 reference and the replay under θ give the same log-probs, bit for bit (the
    reference was replayed without autograd, which picks other kernels: ~1e-5 apart on the additive head)."""
    actor = tiny_actor()
    batch = MultiIntentCollector(SceneBanditEnv(pool, 2, 16, image_keys=(keys.BEV,)), actor, "multi").next()
    loss_fn = MultiIntentGRPOLoss(actor)
    current = loss_fn._log_prob(batch).detach()
    assert torch.equal(loss_fn.reference_log_prob(batch), current)
    assert float(loss_fn(batch)["kl_to_ref"]) == 0.0


def test_no_parameter_moves_when_every_group_has_zero_spread(pool):
    actor = tiny_actor()
    env = SceneBanditEnv(pool, 2, 16, constant_reward, image_keys=(keys.BEV,))
    collector = MultiIntentCollector(env, actor, "multi")
    loss_fn = MultiIntentGRPOLoss(actor)
    start = {k: v.detach().clone() for k, v in actor.named_parameters()}
    optimizer = torch.optim.Adam(actor.parameters(), lr=1e-3)
    for _ in range(3):
        out = loss_fn(collector.next())
        assert float(out["zero_spread_fraction"]) == 1.0
        optimizer.zero_grad()
        (out["loss_objective"] + out["loss_kl_to_ref"]).backward()
        optimizer.step()
    moved = [k for k, v in actor.named_parameters() if not torch.equal(v, start[k])]
    assert moved == []


def test_a_zero_spread_group_adds_nothing_to_the_gradient(pool):
    """Group 0 has equal rewards: the batch's gradient is half the gradient of group 1 alone (the loss is a mean
    over all samples), even with the weights far from the reference, where its k3 term is large."""
    actor = tiny_actor()
    batch = MultiIntentCollector(
        SceneBanditEnv(pool, 2, 16, half_constant_reward, image_keys=(keys.BEV,)), actor, "multi"
    ).next()
    loss_fn = MultiIntentGRPOLoss(actor)
    with torch.no_grad():
        for p in actor.parameters():
            p.add_(0.05 * torch.randn_like(p))  # away from the frozen reference

    def grads(td):
        actor.zero_grad()
        out = loss_fn(td)
        (out["loss_objective"] + out["loss_kl_to_ref"]).backward()
        return torch.cat([p.grad.flatten() for p in actor.parameters() if p.grad is not None]), out

    both, out = grads(batch)
    assert float(out["zero_spread_fraction"]) == 0.5 and float(out["kl_to_ref"]) > 1e-3
    alone, _ = grads(batch[1:2])
    assert float((2 * both - alone).norm()) <= 1e-4 * float(alone.norm())


def test_a_time_dimension_is_never_taken_for_the_groups():
    """A Collector with frames_per_batch = 2x the env batch returns [G, K, 2]: normalising over the 2 time steps
    (advantages ±1) instead of over K was silent; such a batch is refused, by the loss and by GroupAdvantage."""
    from dial_trl.objectives.grpo import GroupAdvantage

    actor = FixedLogProbActor(torch.zeros(2, 8, 2))
    batch = TensorDict(
        {
            "action": torch.zeros(2, 8, 2, 3),
            "action_log_prob": torch.zeros(2, 8, 2),
            ("next", "reward"): torch.randn(2, 8, 2, 1),
        },
        [2, 8, 2],
    )
    with pytest.raises(ValueError, match="time steps"):
        MultiIntentGRPOLoss(actor)(batch)
    with pytest.raises(ValueError, match="time steps"):
        GroupAdvantage().inv(batch)


def test_non_finite_rewards_are_refused_naming_the_groups():
    from dial_trl.objectives.grpo import GroupAdvantage

    actor = FixedLogProbActor(torch.zeros(2, 4))
    reward = torch.tensor([[1.0, 2.0, 3.0, 4.0], [1.0, float("nan"), 3.0, 4.0]])
    batch = TensorDict(
        {"action": torch.zeros(2, 4, 3), "action_log_prob": torch.zeros(2, 4), ("next", "reward"): reward[..., None]},
        [2, 4],
    )
    with pytest.raises(ValueError, match="non-finite reward.*group"):
        MultiIntentGRPOLoss(actor)(batch)
    with pytest.raises(ValueError, match="non-finite reward"):
        GroupAdvantage().inv(batch)


@pytest.mark.parametrize("bad", [-0.2, 1.5, (0.1, 0.2, 0.3), float("nan")])
def test_an_impossible_clip_epsilon_is_refused(bad):
    with pytest.raises(ValueError, match="clip_epsilon"):
        MultiIntentGRPOLoss(FixedLogProbActor(torch.zeros(2, 4)), clip_epsilon=bad)


def test_zero_spread_fraction_is_the_same_from_a_replay_buffer_as_from_the_grouped_batch():
    """Advantages computed by GroupAdvantage at write time: the loss once read zero_spread_fraction 0.0 from the
    buffer's minibatches (0.25 on the same batch grouped directly)."""
    from torchrl.data import LazyTensorStorage, ReplayBuffer, SamplerWithoutReplacement

    from dial_trl.objectives.grpo import GroupAdvantage

    reward = torch.tensor([[4.0] * 4, [1.0, 2.0, 3.0, 4.0], [0.0, 1.0, 0.0, 1.0], [2.0, 5.0, 2.0, 2.0]])
    batch = TensorDict(
        {"action": torch.zeros(4, 4, 3), "action_log_prob": torch.zeros(4, 4), ("next", "reward"): reward[..., None]},
        [4, 4],
    )
    direct = MultiIntentGRPOLoss(FixedLogProbActor(torch.zeros(4, 4)))(batch)
    assert float(direct["zero_spread_fraction"]) == 0.25
    rb = ReplayBuffer(
        storage=LazyTensorStorage(16), sampler=SamplerWithoutReplacement(), batch_size=16, transform=GroupAdvantage()
    )
    rb.extend(batch)
    mini = rb.sample()
    out = MultiIntentGRPOLoss(FixedLogProbActor(torch.zeros(16)))(mini)
    assert float(out["zero_spread_fraction"]) == 0.25


# ---------------------------------------------------------------- composing with plain TorchRL
def gaussian_actor(**kw):
    torch.manual_seed(0)
    net = nn.Sequential(nn.Linear(3, 4), NormalParamExtractor())
    module = TensorDictModule(net, in_keys=["obs"], out_keys=["loc", "scale"])
    return ProbabilisticActor(
        module, in_keys=["loc", "scale"], distribution_class=TanhNormal, return_log_prob=True, **kw
    )


def test_group_advantage_feeds_torchrl_clip_ppo_loss_the_clipped_objective_it_should():
    """GroupAdvantage writes advantages as TorchRL's estimators do, [..., 1] like the reward, so ClipPPOLoss reads
    the per-sample objective (an [M] advantage broadcast against its [M, 1] ratio: 0.0215 instead of 0.0834)."""
    from torchrl.data import LazyTensorStorage, ReplayBuffer
    from torchrl.objectives import ClipPPOLoss

    from dial_trl.objectives.grpo import GroupAdvantage

    actor = gaussian_actor()
    td = TensorDict({"obs": torch.randn(2, 4, 3)}, batch_size=[2, 4])
    with set_interaction_type(InteractionType.RANDOM), torch.no_grad():
        td = actor(td)
    td["action_log_prob"] = td["action_log_prob"] + torch.linspace(-0.3, 0.3, 8).reshape(2, 4)  # ratio != 1
    td[("next", "reward")] = torch.tensor([[1.0, 2.0, 4.0, 0.0], [3.0, 3.5, 0.5, 1.0]])[..., None]
    rb = ReplayBuffer(storage=LazyTensorStorage(8), batch_size=8, transform=GroupAdvantage())
    rb.extend(td)
    stored = rb[:]
    assert stored["advantage"].shape == (8, 1)
    out = ClipPPOLoss(actor, critic_network=None, entropy_bonus=False, clip_epsilon=0.2)(stored)
    # by hand, per sample: A from eq. (3) per group, ratio from the replayed log-prob, the clipped minimum
    with torch.no_grad():
        lp = actor.get_dist(stored).log_prob(stored["action"])
    ratio = (lp - stored["action_log_prob"]).exp()
    reward = td[("next", "reward")].squeeze(-1)
    adv = ((reward - reward.mean(-1, keepdim=True)) / (reward.std(-1, unbiased=False, keepdim=True) + 1e-6)).reshape(-1)
    hand = -torch.minimum(ratio * adv, ratio.clamp(0.8, 1.2) * adv).mean()
    assert float(out["loss_objective"]) == pytest.approx(float(hand), rel=1e-5)
    assert float(MultiIntentGRPOLoss(actor, kl_to_ref_coeff=0.0)(stored)["loss_objective"]) == pytest.approx(
        float(hand), rel=1e-5
    )


def test_a_flat_minibatch_regrouped_by_id_must_hold_whole_groups():
    """With group ids and no advantages, a flat minibatch is regrouped only when the loss knows the group size and
    every group in it is whole: half a group would be normalised on its own."""
    reward = torch.tensor([1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0])
    gid = torch.tensor([0, 0, 0, 0, 1, 1, 1, 1])
    batch = TensorDict(
        {"action": torch.zeros(8, 3), "action_log_prob": torch.zeros(8), ("next", "reward"): reward, "group_id": gid},
        [8],
    )
    half = batch[torch.tensor([0, 1, 4, 5])]  # two samples of each group
    with pytest.raises(ValueError, match="group_size"):
        MultiIntentGRPOLoss(FixedLogProbActor(torch.zeros(4)))(half)
    with pytest.raises(ValueError, match="whole groups"):
        MultiIntentGRPOLoss(FixedLogProbActor(torch.zeros(4)), group_size=4)(half)
    out = MultiIntentGRPOLoss(FixedLogProbActor(torch.zeros(8)), group_size=4)(batch)
    assert float(out["advantage_abs_mean"]) == pytest.approx((1.5 + 0.5) / 2 / math.sqrt(1.25), rel=1e-5)


def test_a_samples_first_layout_is_refused_when_the_group_ids_say_so():
    """[K, G] (samples along dim 0) with the default group_dim −1: the ids show the groups run along dim 0."""
    reward = torch.randn(4, 2)
    gid = torch.tensor([[0, 1]] * 4)  # group g is column g
    batch = TensorDict(
        {
            "action": torch.zeros(4, 2, 3),
            "action_log_prob": torch.zeros(4, 2),
            ("next", "reward"): reward,
            "group_id": gid,
        },
        [4, 2],
    )
    with pytest.raises(ValueError, match="group_dim"):
        MultiIntentGRPOLoss(FixedLogProbActor(torch.zeros(4, 2)))(batch)
    MultiIntentGRPOLoss(FixedLogProbActor(torch.zeros(4, 2)), group_dim=0)(batch)  # told where the groups are


def test_a_shared_prefix_actor_refuses_a_batch_whose_groups_do_not_share_the_scene(pool):
    """share_prefix encodes index 0 of the last dim for the whole group: a [K, scenes] batch would give every
    sample the wrong scene (ratio 1.06 on a fresh batch)."""
    actor = tiny_actor()
    env = SceneBanditEnv(pool, num_scenes=2, group_size=4, reward_fn=constant_reward, image_keys=(keys.BEV,))
    td = env.reset()  # [2 scenes, 4]
    td["intent"] = torch.zeros(2, 4, dtype=torch.long)
    with torch.no_grad():
        actor(td.clone())  # the grouped layout is fine
        with pytest.raises(ValueError, match="share_prefix"):
            actor(td.transpose(0, 1).contiguous())


def test_weights_loaded_after_the_loss_was_built_are_named_at_the_first_update():
    actor = FixedLogProbActor(torch.zeros(2, 4))
    batch = hand_batch(torch.zeros(2, 4), torch.tensor([[1.0, 2.0, 3.0, 4.0], [0.0, 1.0, 0.0, 2.0]]))
    loss = MultiIntentGRPOLoss(actor)
    with torch.no_grad():
        actor.logp.add_(0.5)  # e.g. load_state_dict of an SFT checkpoint after building the loss
    with pytest.warns(UserWarning, match="refresh_reference"):
        loss(batch)
    fresh = MultiIntentGRPOLoss(FixedLogProbActor(torch.zeros(2, 4)))
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        fresh(batch)  # no warning when the weights are the reference's
        resumed = MultiIntentGRPOLoss(actor)
        resumed.load_state_dict(loss.state_dict())  # a resume restores the reference: the weights may differ
        resumed(batch)


def test_the_log_prob_key_follows_a_probabilistic_actor():
    actor = gaussian_actor(log_prob_key="my_lp")
    assert MultiIntentGRPOLoss(actor).tensor_keys.sample_log_prob == "my_lp"


def test_an_intent_outside_the_vocabulary_is_refused_naming_it(pool):
    actor = tiny_actor()
    env = SceneBanditEnv(pool, num_scenes=1, group_size=2, reward_fn=constant_reward, image_keys=(keys.BEV,))
    td = env.reset()
    td["intent"] = torch.tensor([[0, 9]])
    with torch.no_grad(), pytest.raises(ValueError, match="intent 9"):
        actor(td)


def test_output_names_are_torchrl_grpo_loss_names_where_they_mean_the_same():
    import dataclasses

    from torchrl.objectives.llm.grpo import GRPOLossOutput

    from dial_trl.objectives.grpo import OUT_KEYS, RENAMED_OUT_KEYS

    theirs = {f.name for f in dataclasses.fields(GRPOLossOutput)}
    shared = {"loss_objective", "clip_fraction", "kl_approx", "ESS", "loss_kl_to_ref", "kl_to_ref"}
    assert shared <= theirs and shared <= set(OUT_KEYS)

    assert set(RENAMED_OUT_KEYS.values()) <= shared and not set(RENAMED_OUT_KEYS) & set(OUT_KEYS)


def test_select_out_keys_keeps_what_is_asked_and_reads_the_former_names():
    """torchrl 0.13's LossModule.select_out_keys once ignored one key and raised on two."""
    actor = FixedLogProbActor(torch.tensor([[0.1, -0.1, 0.0, 0.2]]))
    td = hand_batch(torch.zeros(1, 4), torch.tensor([[1.0, 2.0, 3.0, 6.0]]))
    for chosen in (("loss_objective",), ("loss_objective", "kl_to_ref")):
        loss_fn = MultiIntentGRPOLoss(actor).select_out_keys(*chosen)
        assert tuple(loss_fn(td.clone()).keys()) == chosen
    with pytest.warns(DeprecationWarning, match="'kl_ref' is now 'kl_to_ref'"):
        loss_fn = MultiIntentGRPOLoss(actor).select_out_keys("loss_objective", "kl_ref")
    assert set(loss_fn(td.clone()).keys()) == {"loss_objective", "kl_to_ref"}
    with pytest.raises(ValueError, match="unknown out key 'loss_kl'"):
        MultiIntentGRPOLoss(actor).select_out_keys("loss_kl")


def test_former_coefficient_names_still_work_and_warn():
    actor = FixedLogProbActor(torch.zeros(1, 4))
    with pytest.warns(DeprecationWarning, match="kl_to_ref_coeff"):
        loss_fn = MultiIntentGRPOLoss(actor, kl_coef=0.01)
    assert loss_fn.kl_to_ref_coeff == 0.01
    with pytest.warns(DeprecationWarning):
        assert (loss_fn.kl_coef, loss_fn.clip_low, loss_fn.clip_high) == (0.01, 0.2, 0.2)


def test_the_former_advantage_function_name_warns_and_agrees():
    from dial_trl.objectives import group_advantages

    r = torch.tensor([[1.0, 2.0, 4.0]])
    with pytest.warns(DeprecationWarning, match="group_relative_advantages"):
        old = group_advantages(r)
    new = group_relative_advantages(r)
    assert torch.equal(old[0], new[0]) and torch.equal(old[1], new[1])


# ---------------------------------------------------------------- a frozen part of the actor
def frozen_encoder_run(pool, share_frozen: bool):
    """Two GRPO updates of the tiny actor with its scene encoder frozen: (actor, loss, the two outputs)."""
    actor = tiny_actor()
    for p in actor.policy.encoder.parameters():
        p.requires_grad_(False)
    env = SceneBanditEnv(pool, 2, 16, reward_fn=make_reward_fn("main", floor=False), image_keys=(keys.BEV,))
    batch = MultiIntentCollector(env, actor, "multi").next()
    loss_fn = MultiIntentGRPOLoss(actor, share_frozen=share_frozen)
    optimizer = torch.optim.Adam([p for p in actor.parameters() if p.requires_grad], lr=1e-2)
    outs = []
    for _ in range(2):
        out = loss_fn(batch)
        (out["loss_objective"] + out["loss_kl_to_ref"]).backward()
        optimizer.step()
        optimizer.zero_grad()
        outs.append(out.detach())
    return actor, loss_fn, outs


def test_a_frozen_parameter_is_its_own_reference_and_the_updates_are_unchanged(pool):
    """The frozen encoder's reference is the encoder's own storage (a VLA's frozen VLM is not copied); trainable
    parameters and buffers (the normaliser's statistics) are copies; the losses of two updates, the k3 term of the
    second (non-zero) included, and the weights after them are bit for bit those of a copied reference."""
    actor, loss_fn, shared = frozen_encoder_run(pool, share_frozen=True)
    current = TensorDict.from_module(actor)
    pairs = list(zip(current.values(True, True), loss_fn.reference_params.data.values(True, True), strict=True))
    frozen = [isinstance(c, nn.Parameter) and not c.requires_grad for c, _ in pairs]
    assert any(frozen) and not all(frozen)
    assert all((c.data_ptr() == r.data_ptr()) == f for (c, r), f in zip(pairs, frozen, strict=True))
    assert any(not isinstance(c, nn.Parameter) for c, _ in pairs)  # buffers are among the copies
    copied_actor, _, copied = frozen_encoder_run(pool, share_frozen=False)
    assert float(shared[1]["kl_to_ref"]) > 0
    for a, b in zip(shared, copied, strict=True):
        assert all(torch.equal(a[k], b[k]) for k in a.keys())
    assert all(
        torch.equal(a, b) for a, b in zip(actor.state_dict().values(), copied_actor.state_dict().values(), strict=True)
    )


def test_a_parameter_unfrozen_after_the_loss_was_built_is_refused(pool):
    """Its shared reference would move with it: the loss says so instead of measuring KL to a moving target."""
    actor = tiny_actor()
    for p in actor.policy.encoder.parameters():
        p.requires_grad_(False)
    batch = MultiIntentCollector(SceneBanditEnv(pool, 2, 16, image_keys=(keys.BEV,)), actor, "multi").next()
    loss_fn, copied = MultiIntentGRPOLoss(actor), MultiIntentGRPOLoss(actor, share_frozen=False)
    for p in actor.policy.encoder.parameters():
        p.requires_grad_(True)
    with pytest.raises(RuntimeError, match="share_frozen=False"):
        loss_fn(batch)
    assert float(copied(batch)["kl_to_ref"]) == 0.0


def test_a_shared_reference_survives_a_checkpoint(pool, tmp_path):
    """Saved and loaded as the GRPO recipe does (the loss's state dict beside the model's, one file read with
    weights_only): the loaded loss gives the same output."""
    actor, loss_fn, _ = frozen_encoder_run(pool, share_frozen=True)
    torch.save({"model": actor.state_dict(), "loss": loss_fn.state_dict()}, tmp_path / "c.pt")
    payload = torch.load(tmp_path / "c.pt", weights_only=True)
    actor2 = tiny_actor()
    for p in actor2.policy.encoder.parameters():
        p.requires_grad_(False)
    loss2 = MultiIntentGRPOLoss(actor2)
    actor2.load_state_dict(payload["model"])
    loss2.load_state_dict(payload["loss"])
    batch = MultiIntentCollector(SceneBanditEnv(pool, 2, 16, image_keys=(keys.BEV,)), actor, "multi").next()
    a, b = loss_fn(batch), loss2(batch)
    assert all(torch.equal(a[k], b[k]) for k in a.keys())
