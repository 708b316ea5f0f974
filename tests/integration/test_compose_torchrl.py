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
    (out["loss_objective"] + out["loss_kl_ref"]).backward()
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
    got = GroupAdvantage().inv(flat)[keys.ADVANTAGE]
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
