"""dial_trl composed into a separate small TorchRL project: only public imports, plain TorchRL
actors, collectors and replay buffers, and our env and GRPO loss. Each former trap is checked to be either handled
or a clear error, never a silent zero."""

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torch.distributions import Normal
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer, SamplerWithoutReplacement
from torchrl.envs import TransformedEnv
from torchrl.envs.transforms import RenameTransform
from torchrl.modules import IndependentNormal, ProbabilisticActor, TanhNormal

from dial_trl import keys
from dial_trl.envs import GT_INTENT, SceneBanditEnv
from dial_trl.envs.synthetic import synthetic_scenes
from dial_trl.objectives import GroupAdvantage, MultiIntentGRPOLoss
from dial_trl.policy import FlowPolicy, IntentFlowActor, Normalizer
from dial_trl.rewards.rfs import make_reward_fn

G, K = 3, 4


def scenes(n: int = 6) -> TensorDict:
    return synthetic_scenes(n, speed_range=(4.0, 14.0), rater_scores=torch.tensor([9.0, 6.0, 3.0]))


class GaussianTrajectory(nn.Module):
    """Mean trajectory from the ego state (straight ahead at the current speed, plus a learned offset)."""

    def __init__(self, squash: float = 1.0):
        super().__init__()
        self.net = nn.Linear(16 * 6 + 1, 40)
        self.log_scale = nn.Parameter(torch.zeros(20, 2))
        self.squash = squash  # TanhNormal: loc and scale live in the pre-tanh space, metres / squash

    def forward(self, state: torch.Tensor, speed: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        t = torch.arange(1, 21, dtype=state.dtype) * 0.25
        base = torch.stack([speed * t, torch.zeros_like(speed * t)], -1)
        x = torch.cat([state.flatten(-2), speed], -1)
        loc = base + self.net(x).unflatten(-1, (20, 2))
        return loc / self.squash, self.log_scale.exp().expand_as(loc) * 0.5 / self.squash


def gaussian_actor(dist: str) -> ProbabilisticActor:
    module = TensorDictModule(
        GaussianTrajectory(150.0 if dist == "tanh" else 1.0),
        in_keys=[keys.STATE, keys.INIT_SPEED],
        out_keys=["loc", "scale"],
    )
    cls, kwargs = {
        "normal": (Normal, {}),
        "independent": (IndependentNormal, {}),
        "tanh": (TanhNormal, {"low": -150.0, "high": 150.0}),
    }[dist]
    return ProbabilisticActor(
        module, in_keys=["loc", "scale"], distribution_class=cls, distribution_kwargs=kwargs, return_log_prob=True
    )


def grad_norm(module: nn.Module) -> float:
    return sum(float(p.grad.abs().sum()) for p in module.parameters() if p.grad is not None)


@pytest.mark.parametrize("dist", ["normal", "independent", "tanh"])
def test_plain_probabilistic_actor_with_torchrl_collector_and_replay_buffer(dist):
    torch.manual_seed(0)
    env = SceneBanditEnv(scenes(), G, K, make_reward_fn("main", floor=False))  # graded even far from the raters
    actor = gaussian_actor(dist)
    collector = Collector(
        env, actor, frames_per_batch=G * K, total_frames=G * K * 2, auto_register_policy_transforms=False
    )
    loss_fn = MultiIntentGRPOLoss(actor)
    batch = next(iter(collector))
    assert batch.batch_size == torch.Size([G, K, 1])  # the collector's time dim: once the trap
    out = loss_fn(batch)
    assert float(out["advantage_abs_mean"]) > 0.1 and float(out["zero_spread_fraction"]) == 0.0
    (out["loss_objective"] + out["loss_kl_to_ref"]).backward()
    assert grad_norm(actor) > 0
    # flat minibatches from a replay buffer: advantages computed at write time by GroupAdvantage
    rb = ReplayBuffer(
        storage=LazyTensorStorage(64), sampler=SamplerWithoutReplacement(), batch_size=6, transform=GroupAdvantage()
    )
    rb.extend(batch)
    mb = rb.sample()
    assert mb.batch_size == torch.Size([6]) and keys.ADVANTAGE in mb.keys()
    assert torch.isfinite(loss_fn(mb)["loss_objective"])
    plain = ReplayBuffer(storage=LazyTensorStorage(64), sampler=SamplerWithoutReplacement(), batch_size=6)
    plain.extend(batch.reshape(-1).exclude(keys.GROUP_ID))
    with pytest.raises(ValueError, match="cannot be grouped"):  # once normalised across unrelated scenes
        loss_fn(plain.sample())
    collector.shutdown()


def test_group_advantage_matches_per_scene_normalisation():
    td = TensorDict(
        {("next", keys.REWARD): torch.tensor([[1.0, 2.0, 3.0], [5.0, 5.0, 8.0]]).unsqueeze(-1)}, batch_size=[2, 3]
    )
    out = GroupAdvantage().inv(td.clone())
    r = torch.tensor([[1.0, 2.0, 3.0], [5.0, 5.0, 8.0]])
    ref = (r - r.mean(1, keepdim=True)) / (r.std(1, unbiased=False, keepdim=True) + 1e-6)
    assert out[keys.ADVANTAGE].shape == (6, 1)  # [..., 1] as TorchRL's advantage estimators write it
    assert torch.allclose(out[keys.ADVANTAGE], ref.reshape(-1, 1))
    # flat with group ids, shuffled: the same numbers
    flat = TensorDict(
        {("next", keys.REWARD): r.reshape(-1), keys.GROUP_ID: torch.tensor([0, 0, 0, 1, 1, 1])}, batch_size=[6]
    )[torch.tensor([4, 0, 5, 2, 1, 3])]
    got = GroupAdvantage(group_size=3).inv(flat)[keys.ADVANTAGE]
    assert torch.allclose(got, ref.reshape(-1, 1)[torch.tensor([4, 0, 5, 2, 1, 3])])


def test_group_dim_other_than_last():
    r = torch.tensor([[1.0, 5.0], [2.0, 5.0], [3.0, 8.0]])  # [K, G]: groups along dim 0
    td = TensorDict({("next", keys.REWARD): r}, batch_size=[3, 2])
    out = GroupAdvantage(group_dim=0).inv(td)[keys.ADVANTAGE]
    ref = (r - r.mean(0)) / (r.std(0, unbiased=False) + 1e-6)
    assert torch.allclose(out, ref.reshape(-1, 1))


def test_intent_flow_actor_with_scene_env_under_a_plain_collector():
    torch.manual_seed(0)
    policy = FlowPolicy(Normalizer.identity(), dim=32, encoder_depth=1, head_depth=1, heads=2, conditioning="additive")
    renamed = IntentFlowActor(policy, "cps", noise_level=0.5, num_steps=3, action_key="plan")
    assert renamed.log_prob_key == "plan_log_prob" and "plan_log_prob" in renamed.out_keys
    named = MultiIntentGRPOLoss(renamed)  # keys follow the actor
    assert named.tensor_keys.sample_log_prob == "plan_log_prob" and named.tensor_keys.action == "plan"
    assert {"plan", "plan_log_prob", keys.INTENT, *policy.observation_keys} <= set(named.in_keys)
    actor = IntentFlowActor(policy, "cps", noise_level=0.5, num_steps=3)
    bare = SceneBanditEnv(scenes(), G, K, make_reward_fn("main", floor=False))
    with pytest.raises(KeyError, match="needs the conditioning intent"):  # once: 'NoneType' has no 'reshape'
        actor(bare.reset())
    # the env's logged intent as the conditioning input, with a stock torchrl transform
    env = TransformedEnv(bare, RenameTransform([GT_INTENT], [keys.INTENT], create_copy=True))
    loss_fn = MultiIntentGRPOLoss(actor)
    collector = Collector(env, actor, frames_per_batch=G * K, total_frames=G * K, auto_register_policy_transforms=False)
    batch = next(iter(collector))
    out = loss_fn(batch)
    assert abs(float(out["ratio_mean"]) - 1.0) < 1e-4  # replay of the stored chains: ratio 1 before any update
    out["loss_objective"].backward()
    assert grad_norm(policy) > 0
    with pytest.raises(NotImplementedError, match="entropy_bonus=False"):
        actor.get_dist(batch.squeeze(-1)).entropy()
    collector.shutdown()


def test_refresh_reference_copies_the_current_weights():
    policy = FlowPolicy(Normalizer.identity(), dim=32, encoder_depth=1, head_depth=1, heads=2, conditioning="additive")
    loss_fn = MultiIntentGRPOLoss(IntentFlowActor(policy, "cps", noise_level=0.5, num_steps=3))
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(1.0)
    before = loss_fn.reference_params.clone()
    loss_fn.refresh_reference()
    now = TensorDict.from_module(loss_fn.actor_network).data
    assert (loss_fn.reference_params.data == now).all()
    assert not (before.data == now).all()


# --- Each trap a TorchRL user met when composing the pieces: now the right result or a one-line error ------------


def floor_reward(pred, raters, scores, init_speed, rater_mask=None):
    return torch.full(pred.shape[:2], 4.0)  # every sample on the RFS floor: every group has zero spread


def first_scene_on_the_floor(pred, raters, scores, init_speed, rater_mask=None):
    r = -pred[..., -1, :].norm(dim=-1)  # graded by the endpoint's distance
    r[0] = 4.0
    return r


def one_nan_reward(pred, raters, scores, init_speed, rater_mask=None):
    r = -pred[..., -1, :].norm(dim=-1)
    r[1, 2] = float("nan")
    return r


def collect(reward_fn, actor, frames: int = G * K) -> TensorDict:
    env = SceneBanditEnv(scenes(), G, K, reward_fn)
    collector = Collector(
        env, actor, frames_per_batch=frames, total_frames=frames, auto_register_policy_transforms=False
    )
    batch = next(iter(collector))
    collector.shutdown()
    return batch


def test_trap_a_collector_time_dimension_is_refused_not_taken_for_the_groups():
    torch.manual_seed(0)
    batch = collect(make_reward_fn("main", floor=False), gaussian_actor("independent"), frames=2 * G * K)
    assert batch.batch_size == torch.Size([G, K, 2])  # two env steps of G scenes x K
    with pytest.raises(ValueError, match="time steps"):
        MultiIntentGRPOLoss(gaussian_actor("independent"))(batch)
    rb = ReplayBuffer(storage=LazyTensorStorage(64), transform=GroupAdvantage())
    with pytest.raises(ValueError, match="time steps"):
        rb.extend(batch)


def test_trap_equal_rewards_move_no_parameter_through_adam():
    torch.manual_seed(0)
    actor = gaussian_actor("independent")
    loss_fn = MultiIntentGRPOLoss(actor)
    optim = torch.optim.Adam(actor.parameters(), lr=1e-2)
    start = {k: v.detach().clone() for k, v in actor.named_parameters()}
    for _ in range(2):
        out = loss_fn(collect(floor_reward, actor))
        assert float(out["zero_spread_fraction"]) == 1.0
        optim.zero_grad()
        (out["loss_objective"] + out["loss_kl_to_ref"]).backward()
        optim.step()
    assert [k for k, v in actor.named_parameters() if not torch.equal(v, start[k])] == []


def whole_trajectory_normal(loc: torch.Tensor, scale: torch.Tensor) -> torch.distributions.Distribution:
    """One log-prob per trajectory (20 waypoints x 2 coordinates as one event), as ClipPPOLoss reads it."""
    return torch.distributions.Independent(Normal(loc, scale), 2)


def test_trap_clip_ppo_loss_reads_group_advantages_per_sample():
    """GroupAdvantage once wrote [M] advantages that ClipPPOLoss broadcast against its [M, 1] log-prob ratio."""
    from torchrl.objectives import ClipPPOLoss

    torch.manual_seed(0)
    module = TensorDictModule(GaussianTrajectory(), in_keys=[keys.STATE, keys.INIT_SPEED], out_keys=["loc", "scale"])
    actor = ProbabilisticActor(
        module, in_keys=["loc", "scale"], distribution_class=whole_trajectory_normal, return_log_prob=True
    )
    batch = collect(make_reward_fn("main", floor=False), actor)
    rb = ReplayBuffer(storage=LazyTensorStorage(64), batch_size=G * K, transform=GroupAdvantage())
    rb.extend(batch)
    mb = rb[:]  # every stored sample, flat
    assert mb[keys.ADVANTAGE].shape == (G * K, 1)
    with torch.no_grad():
        for p in actor.parameters():
            p.add_(0.003 * torch.randn_like(p))  # ratios away from 1
    log_prob_key = actor.log_prob_keys[0]
    ppo = ClipPPOLoss(actor, critic_network=None, entropy_bonus=False, clip_epsilon=0.2, normalize_advantage=False)
    ppo.set_keys(sample_log_prob=log_prob_key)
    # by hand: -mean(min(rho A, clip(rho) A)) over the samples, with A from eq. (3) within each scene
    with torch.no_grad():
        rho = (actor.get_dist(mb).log_prob(mb[keys.ACTION]) - mb[log_prob_key]).exp()
    r, gid = mb["next", keys.REWARD].reshape(-1), mb[keys.GROUP_ID].reshape(-1)
    adv = torch.stack(
        [(r[i] - r[gid == gid[i]].mean()) / (r[gid == gid[i]].std(unbiased=False) + 1e-6) for i in range(len(r))]
    )
    assert rho.std() > 1e-3  # the ratios do differ
    expected = -torch.minimum(rho * adv, rho.clamp(0.8, 1.2) * adv).mean()
    assert float(ppo(mb.clone())["loss_objective"]) == pytest.approx(float(expected), rel=1e-4, abs=1e-6)
    grpo = MultiIntentGRPOLoss(actor, kl_to_ref_coeff=0.0)
    assert float(grpo(mb.clone())["loss_objective"]) == pytest.approx(float(expected), rel=1e-4, abs=1e-6)


def test_trap_a_10_hz_trajectory_is_refused_by_the_reward():
    pred = torch.zeros(2, 4, 50, 2)  # 5 s at 10 Hz instead of WOD-E2E's 4 Hz
    raters = torch.zeros(2, 3, 50, 2)
    with pytest.raises(ValueError, match="20 waypoints"):
        make_reward_fn("main", floor=False)(pred, raters, torch.tensor([[9.0, 5.0, 1.0]] * 2), torch.ones(2))


def test_trap_a_nan_reward_is_refused_naming_its_group():
    torch.manual_seed(0)
    batch = collect(one_nan_reward, gaussian_actor("independent"))
    with pytest.raises(ValueError, match="non-finite reward.*group"):
        MultiIntentGRPOLoss(gaussian_actor("independent"))(batch)
    with pytest.raises(ValueError, match="non-finite reward"):
        ReplayBuffer(storage=LazyTensorStorage(64), transform=GroupAdvantage()).extend(batch)


def test_trap_half_a_group_from_a_plain_buffer_is_refused():
    torch.manual_seed(0)
    batch = collect(make_reward_fn("main", floor=False), gaussian_actor("independent"))
    rb = ReplayBuffer(storage=LazyTensorStorage(64), sampler=SamplerWithoutReplacement(), batch_size=K // 2)
    rb.extend(batch.reshape(-1))  # flat, with group ids, no advantages
    mb = rb.sample()
    with pytest.raises(ValueError, match="group_size"):
        MultiIntentGRPOLoss(gaussian_actor("independent"))(mb)
    with pytest.raises(ValueError, match="whole groups"):
        MultiIntentGRPOLoss(gaussian_actor("independent"), group_size=K)(mb)


def test_trap_zero_spread_fraction_reads_the_same_from_the_buffer():
    torch.manual_seed(0)
    actor = gaussian_actor("independent")
    batch = collect(first_scene_on_the_floor, actor)
    loss_fn = MultiIntentGRPOLoss(actor)
    assert float(loss_fn(batch)["zero_spread_fraction"]) == pytest.approx(1 / G)
    rb = ReplayBuffer(storage=LazyTensorStorage(64), batch_size=G * K, transform=GroupAdvantage())
    rb.extend(batch)
    assert float(loss_fn(rb[:])["zero_spread_fraction"]) == pytest.approx(1 / G)  # the stored samples, flat


def test_trap_weights_loaded_after_the_loss_was_built_are_named():
    torch.manual_seed(0)
    actor = gaussian_actor("independent")
    loss_fn = MultiIntentGRPOLoss(actor)
    trained = gaussian_actor("independent")  # e.g. an SFT checkpoint loaded after building the loss
    actor.load_state_dict(trained.state_dict())
    with pytest.warns(UserWarning, match="refresh_reference"):
        loss_fn(collect(make_reward_fn("main", floor=False), actor))
    loss_fn.refresh_reference()
    assert float(loss_fn(collect(make_reward_fn("main", floor=False), actor))["kl_to_ref"]) == 0.0


def test_trap_keys_and_hyperparameters_are_checked_where_they_are_given():
    module = TensorDictModule(GaussianTrajectory(), in_keys=[keys.STATE, keys.INIT_SPEED], out_keys=["loc", "scale"])
    actor = ProbabilisticActor(
        module,
        in_keys=["loc", "scale"],
        distribution_class=IndependentNormal,
        return_log_prob=True,
        log_prob_key="plan_log_prob",
    )
    assert MultiIntentGRPOLoss(actor).tensor_keys.sample_log_prob == "plan_log_prob"
    for bad in (-0.2, 1.5, (0.1, 0.2, 0.3)):
        with pytest.raises(ValueError, match="clip_epsilon"):
            MultiIntentGRPOLoss(actor, clip_epsilon=bad)
    policy = FlowPolicy(Normalizer.identity(), dim=32, encoder_depth=1, head_depth=1, heads=2, conditioning="additive")
    flow = IntentFlowActor(policy, "cps", noise_level=0.5, num_steps=3)
    td = SceneBanditEnv(scenes(), 1, 2, floor_reward).reset()
    td[keys.INTENT] = torch.tensor([[0, 9]])
    with torch.no_grad(), pytest.raises(ValueError, match="intent 9"):
        flow(td)


# --- Traps of a TorchRL user composing with today's stack: each once a wrong number, now refused ------------------


def test_trap_an_ordinary_env_collected_over_time_steps_is_not_taken_for_groups():
    """A batch-[N] env collected over T steps gives [N, T] (TorchRL names the last dim "time"): once read as N
    groups of T samples, each env's time steps normalised together."""
    torch.manual_seed(0)
    r = torch.randn(3, 5, 1)
    batch = TensorDict({("next", keys.REWARD): r, ("next", keys.DONE): torch.ones(3, 5, 1, dtype=torch.bool)}, [3, 5])
    batch.refine_names(None, "time")
    with pytest.raises(ValueError, match="time dim of 5 time steps"):
        ReplayBuffer(storage=LazyTensorStorage(64), transform=GroupAdvantage()).extend(batch)
    batch[keys.ACTION] = torch.zeros(3, 5, 20, 2)
    batch["action_log_prob"] = torch.zeros(3, 5)
    with pytest.raises(ValueError, match="time dim of 5 time steps"):
        MultiIntentGRPOLoss(gaussian_actor("independent"))(batch)
    # a size-1 time dim ([G, K, 1] from a one-step env) is still the collector's, squeezed as before
    one = TensorDict({("next", keys.REWARD): r[:, :, None]}, [3, 5, 1]).refine_names(None, None, "time")
    assert ReplayBuffer(storage=LazyTensorStorage(64), transform=GroupAdvantage())._transform.inv(one).shape == (15,)


def test_trap_samples_whose_episode_goes_on_are_refused():
    done = torch.ones(G, K, 1, dtype=torch.bool)
    done[1, 2] = False  # a multi-step env's sample: not a whole trajectory
    batch = TensorDict({("next", keys.REWARD): torch.randn(G, K, 1), ("next", keys.DONE): done}, [G, K])
    with pytest.raises(ValueError, match="1 of 12 samples"):
        GroupAdvantage().inv(batch)


def test_trap_a_group_split_over_extend_calls_is_refused():
    """Two samples of each group per extend (equal sizes: once silently normalised in halves), and one sample per
    extend (once: every group zero-spread, the loss 0)."""
    torch.manual_seed(0)
    r = torch.randn(G, K)
    flat = TensorDict(
        {("next", keys.REWARD): r.reshape(-1, 1), keys.GROUP_ID: torch.arange(G).repeat_interleave(K)}, [G * K]
    )
    halves = flat.reshape(G, K)[:, : K // 2].reshape(-1)
    with pytest.raises(ValueError, match="group_size=K"):
        ReplayBuffer(storage=LazyTensorStorage(64), transform=GroupAdvantage()).extend(halves)
    with pytest.raises(ValueError, match=f"whole groups of {K} samples"):
        ReplayBuffer(storage=LazyTensorStorage(64), transform=GroupAdvantage(group_size=K)).extend(halves)
    rb = ReplayBuffer(storage=LazyTensorStorage(64), transform=GroupAdvantage())
    rb.extend(TensorDict({("next", keys.REWARD): r[:, :2, None]}, [G, 2]))  # the buffer's groups: 2 samples
    with pytest.raises(ValueError, match="groups of 3 samples, but this buffer's groups hold 2"):
        rb.extend(TensorDict({("next", keys.REWARD): r[:, :3, None]}, [G, 3]))
    with pytest.raises(ValueError, match=f"whole groups of {K} samples"):  # one sample per extend
        ReplayBuffer(storage=LazyTensorStorage(64), transform=GroupAdvantage(group_size=K)).extend(flat[:1])
    # whole groups, flat and shuffled, with the size known: eq. (3) by hand
    rb = ReplayBuffer(storage=LazyTensorStorage(64), transform=GroupAdvantage(group_size=K))
    perm = torch.randperm(G * K)
    rb.extend(flat[perm])
    ref = ((r - r.mean(1, keepdim=True)) / (r.std(1, unbiased=False, keepdim=True) + 1e-6)).reshape(-1, 1)[perm]
    assert torch.allclose(rb[:][keys.ADVANTAGE], ref)


def test_trap_an_advantage_without_its_trailing_dim_is_refused():
    """keys.py once documented advantages [*]: ClipPPOLoss broadcasts them against its [M, 1] ratio."""
    torch.manual_seed(0)
    actor = gaussian_actor("independent")
    batch = collect(make_reward_fn("main", floor=False), actor).reshape(-1)
    batch[keys.ADVANTAGE] = torch.randn(G * K)
    with pytest.raises(ValueError, match=r"advantages are \[\*, 1\]"):
        MultiIntentGRPOLoss(actor)(batch)
    batch[keys.ADVANTAGE] = batch[keys.ADVANTAGE].unsqueeze(-1)
    out = MultiIntentGRPOLoss(actor, kl_to_ref_coeff=0.0)(batch)
    # at the rollout weights every ratio is 1: the objective is -mean(A)
    assert float(out["loss_objective"]) == pytest.approx(-float(batch[keys.ADVANTAGE].mean()), abs=1e-6)


def flow_batch() -> tuple[IntentFlowActor, TensorDict]:
    torch.manual_seed(0)
    policy = FlowPolicy(Normalizer.identity(), dim=32, encoder_depth=1, head_depth=1, heads=2, conditioning="additive")
    actor = IntentFlowActor(policy, "cps", noise_level=0.5, num_steps=3)
    td = SceneBanditEnv(scenes(), 1, 2, floor_reward).reset()
    td[keys.INTENT] = torch.tensor([[0, 3]])
    with torch.no_grad():
        return actor, actor(td)


def test_trap_the_path_log_prob_is_only_that_of_the_stored_sample():
    actor, td = flow_batch()
    dist = actor.get_dist(td)
    a = td[keys.ACTION]
    assert torch.equal(dist.log_prob(a.clone()), dist.log_prob(a))
    with pytest.raises(ValueError, match="differs from the stored chain's endpoint"):
        dist.log_prob(a + 5.0)  # once the same log-prob as the stored action's


def test_trap_clip_ppo_loss_with_its_default_entropy_bonus_names_the_way_out():
    from torchrl.objectives import ClipPPOLoss

    actor, td = flow_batch()
    td[keys.ADVANTAGE] = torch.randn(1, 2, 1)
    ppo = ClipPPOLoss(actor, critic_network=None, normalize_advantage=False)  # entropy_bonus=True by default
    with pytest.raises(NotImplementedError, match="entropy_bonus=False"):
        ppo(td)
    with pytest.raises(NotImplementedError, match="entropy_bonus=False"):
        actor.get_dist(td).sample()
