"""Stage 2: scene env, grouped collector, GRPO loss, and the recipe end to end (issue #7)."""

import math
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import InteractionType, TensorDictModule, set_interaction_type
from torch import nn
from torchrl.envs.utils import check_env_specs
from torchrl.modules import NormalParamExtractor, ProbabilisticActor, TanhNormal

from dial_trl import keys
from dial_trl.checkpoint import load_checkpoint
from dial_trl.collectors.multi_intent import MultiIntentCollector, assign_intents
from dial_trl.data import load_frames
from dial_trl.envs.scene_bandit import GT_INTENT, TOP_RATER_INTENT, SceneBanditEnv
from dial_trl.objectives.grpo import MultiIntentGRPOLoss, group_advantages, grouped_by_id
from dial_trl.policy.actor import IntentFlowActor, check_replay
from dial_trl.policy.model import FlowPolicy
from dial_trl.policy.normalizer import Normalizer
from dial_trl.rewards.rfs import rater_feedback_score, shaped_rfs
from dial_trl.training import read_metrics

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def pool(smoke_benchmark):
    return load_frames(smoke_benchmark / "rfs_pool").frames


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
        FlowPolicy(norm, dim=32, encoder_depth=1, head_depth=1, heads=2), num_steps=4, share_prefix=True, **kw
    )


# ---------------------------------------------------------------- advantages
def test_advantages_average_to_zero_per_group_and_have_unit_spread():
    r = torch.randn(5, 16) * 3 + 7
    adv, zero = group_advantages(r)
    assert torch.allclose(adv.mean(-1), torch.zeros(5), atol=1e-5)
    assert torch.allclose(adv.std(-1, unbiased=False), torch.ones(5), atol=1e-4)
    assert not zero.any()


def test_zero_spread_group_gets_exactly_zero_advantage():
    r = torch.tensor([[4.0] * 16, [1.0, 2.0] * 8, [7.3] * 16])
    adv, zero = group_advantages(r)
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
    loss_fn = MultiIntentGRPOLoss(actor, clip_epsilon=0.2, kl_coef=0.0)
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
    loss_fn = MultiIntentGRPOLoss(actor, kl_coef=0.002)
    out = loss_fn(hand_batch(old, torch.randn(2, 4)))
    assert float(out["kl_ref"]) == 0.0 and float(out["loss_kl_ref"]) == 0.0
    with torch.no_grad():
        actor.logp.copy_(torch.randn(2, 4))
    out = loss_fn(hand_batch(old, torch.randn(2, 4)))
    d = -actor.logp.detach()  # reference log-prob is 0, Δ = 0 − logp
    k3 = (torch.exp(d) - d - 1).mean()
    assert float(out["kl_ref"]) == pytest.approx(float(k3), rel=1e-5) and float(k3) > 0
    assert float(out["loss_kl_ref"]) == pytest.approx(0.002 * float(k3), rel=1e-5)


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
    env = SceneBanditEnv(pool, num_scenes=2, group_size=16, image_keys=(keys.BEV,))
    batch = MultiIntentCollector(env, actor, "multi", samples_per_intent=2).next()
    out = MultiIntentGRPOLoss(actor)(batch)
    assert float(out["ratio_mean"]) == pytest.approx(1.0, abs=1e-4) and float(out["clip_fraction"]) == 0.0
    assert float(out["kl_ref"]) == pytest.approx(0.0, abs=1e-6)
    (out["loss_objective"] + out["loss_kl_ref"]).backward()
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


# ---------------------------------------------------------------- env and collector
def test_env_specs_and_rewards(pool):
    env = SceneBanditEnv(pool, num_scenes=3, group_size=4)
    check_env_specs(env)
    td = env.reset()
    assert td.batch_size == (3, 4) and (td[keys.GROUP_ID] == td[keys.GROUP_ID][:, :1]).all()
    td["action"] = td[keys.RATER_TRAJECTORIES][:, :, 1]
    out = env.step(td)["next"]
    r, y, v = td[keys.RATER_TRAJECTORIES][:, 0], td[keys.RATER_SCORES][:, 0], td[keys.INIT_SPEED][:, 0, 0]
    want = shaped_rfs(td["action"], r, y, v).score
    assert torch.allclose(out[keys.REWARD].squeeze(-1), want)
    assert torch.allclose(out["rfs"].squeeze(-1), rater_feedback_score(td["action"], r, y, v).score)


def test_env_draws_every_scene_once_per_epoch(pool):
    n = pool.batch_size[0]
    env = SceneBanditEnv(pool, num_scenes=2, group_size=1, seed=3)
    seen = torch.cat([env.reset()["scene.index"][:, 0, 0] for _ in range(n // 2)])
    assert sorted(seen.tolist()) == list(range(n))


@pytest.mark.parametrize("strategy", ["multi", "gt", "top_rater", "random", "predicted"])
def test_collector_group_layout_and_intents(pool, strategy):
    actor = tiny_actor()
    s = 2 if strategy == "multi" else 16
    env = SceneBanditEnv(pool, num_scenes=3, group_size=16)
    coll = MultiIntentCollector(env, actor, strategy, samples_per_intent=s, intent_predictor=actor.predict_intent)
    b = coll.next()
    assert b.batch_size == (3, 16)
    for k in (
        keys.ACTION,
        keys.CHAIN,
        keys.ACTION_LOG_PROB,
        keys.INTENT,
        keys.SAMPLE_INDEX,
        keys.GROUP_ID,
        ("next", keys.REWARD),
        "scene.index",
    ):
        assert k in b.keys(True)
    intents = b[keys.INTENT][..., 0]
    if strategy == "multi":
        assert intents[0].tolist() == [i for i in range(8) for _ in range(2)]
        assert b[keys.SAMPLE_INDEX][0].tolist() == [0, 1] * 8
    else:
        assert (intents == intents[:, :1]).all()  # C = 1 per group
        assert b[keys.SAMPLE_INDEX][0].tolist() == list(range(16))
        if strategy == "gt":
            assert torch.equal(intents[:, 0], b[GT_INTENT][:, 0, 0])
        if strategy == "top_rater":
            assert torch.equal(intents[:, 0], b[TOP_RATER_INTENT][:, 0, 0])
        if strategy == "predicted":
            assert torch.equal(intents[:, 0], actor.predict_intent(b[:, 0]))
    # the K proposals of a group differ (noise) and share one group id
    assert (b[keys.GROUP_ID] == b[keys.GROUP_ID][:, :1]).all()
    assert not torch.allclose(b[keys.ACTION][:, 0], b[keys.ACTION][:, 1])


def test_collector_rejects_a_mismatched_group_size(pool):
    env = SceneBanditEnv(pool, num_scenes=2, group_size=8)
    with pytest.raises(ValueError, match="K=16"):
        MultiIntentCollector(env, tiny_actor(), "multi", samples_per_intent=2)


def test_assign_intents_random_is_one_uniform_draw_per_group():
    intents, _ = assign_intents("random", 2000, 8, 4, generator=torch.Generator().manual_seed(0))
    assert (intents == intents[:, :1]).all()
    counts = torch.bincount(intents[:, 0], minlength=8).float() / 2000
    assert (counts - 0.125).abs().max() < 0.03


def test_collector_with_another_env_and_policy():
    """A toy [G, K] env and a non-flow policy: the collector only needs the batch layout and ``intent``."""
    from torchrl.data import Composite, Unbounded
    from torchrl.envs import EnvBase

    class LineEnv(EnvBase):
        def __init__(self):
            super().__init__(batch_size=torch.Size([2, 8]))
            self.observation_spec = Composite(x=Unbounded(shape=(2, 8, 1)), shape=(2, 8))
            self.action_spec = Unbounded(shape=(2, 8, 1))
            self.reward_spec = Unbounded(shape=(2, 8, 1))

        def _reset(self, td=None, **kw):
            return TensorDict({"x": torch.ones(2, 8, 1)}, batch_size=self.batch_size)

        def _step(self, td):
            d = torch.ones(2, 8, 1, dtype=torch.bool)
            return TensorDict(
                {"x": td["x"], "reward": -(td["action"] - 3.0).abs(), "done": d, "terminated": d},
                batch_size=self.batch_size,
            )

        def _set_seed(self, seed):
            pass

    def policy(td):
        td["action"] = td["intent"].float()
        td[keys.ACTION_LOG_PROB] = torch.zeros(td.batch_size)
        return td

    b = MultiIntentCollector(LineEnv(), policy, "multi", num_intents=4, samples_per_intent=2).next()
    assert b["action"][0, :, 0].tolist() == [0, 0, 1, 1, 2, 2, 3, 3]
    assert b["next", "reward"][0, :, 0].tolist() == [-3, -3, -2, -2, -1, -1, 0, 0]


# ---------------------------------------------------------------- the recipe


@pytest.fixture(scope="module")
def sft_checkpoint(smoke_benchmark, tmp_path_factory, load_recipe):
    run = tmp_path_factory.mktemp("sft") / "run"
    sft = load_recipe("sft")
    old = signal.getsignal(signal.SIGINT)
    path = sft.main(
        [
            "--preset",
            "smoke",
            "--data.dataset",
            str(smoke_benchmark),
            "--run.dir",
            str(run),
            "--run.wandb",
            "false",
            "--optim.steps",
            "10",
            "--eval.every",
            "100",
        ]
    )
    signal.signal(signal.SIGINT, old)
    return path


@pytest.mark.slow
def test_smoke_recipe_runs_end_to_end_as_a_subprocess(tmp_path, sft_checkpoint):
    run = tmp_path / "grpo"
    done = subprocess.run(
        [
            sys.executable,
            "recipes/grpo_multi_intent.py",
            "--preset",
            "smoke",
            "--init.sft_checkpoint",
            str(sft_checkpoint),
            "--run.dir",
            str(run),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        env={**os.environ, "WANDB_MODE": "offline"},
        timeout=300,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    assert "replay check passed" in done.stdout + done.stderr
    rows = read_metrics(run)
    assert [r["step"] for r in rows if "eval/rfs/held_out" in r] == [0, 2, 4]
    train = [r for r in rows if "losses/loss_objective" in r]
    assert len(train) == 4 and all(r["time/update_s"] > 0 for r in train)
    assert (run / "checkpoints" / "best.pt").exists() and list((run / "wandb").glob("offline-run-*"))
    # the smoke run learns: graded rewards give non-zero advantages, and the weights move away from the SFT ones
    assert all(r["train/zero_spread_fraction"] < 1.0 and r["train/advantage_abs_mean"] > 0.1 for r in train)
    sft_w, grpo_w = load_checkpoint(sft_checkpoint)["model"], load_checkpoint(run / "checkpoints" / "last.pt")["model"]
    moved = max(float((grpo_w[k].float() - sft_w[k].float()).abs().max()) for k in sft_w)
    assert moved > 1e-5


def test_missing_sft_checkpoint_is_a_clear_error(tmp_path):
    done = subprocess.run(
        [
            sys.executable,
            "recipes/grpo_multi_intent.py",
            "--init.sft_checkpoint",
            str(tmp_path / "none.pt"),
            "--run.dir",
            str(tmp_path / "r"),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode != 0 and "recipes/sft.py" in done.stderr


def test_resume_is_exact(tmp_path, sft_checkpoint, load_recipe):
    grpo = load_recipe("grpo_multi_intent")
    common = [
        "--preset",
        "smoke",
        "--init.sft_checkpoint",
        str(sft_checkpoint),
        "--run.wandb",
        "false",
        "--optim.iterations",
        "4",
        "--eval.every",
        "100",
    ]
    old = signal.getsignal(signal.SIGINT)
    grpo.main([*common, "--run.dir", str(tmp_path / "full"), "--run.checkpoint_every", "4"])
    split = tmp_path / "split"
    grpo.main([*common, "--optim.iterations", "2", "--run.dir", str(split), "--run.checkpoint_every", "2"])
    grpo.main(
        [
            *common,
            "--run.dir",
            str(split),
            "--run.checkpoint_every",
            "4",
            "--run.resume",
            "true",
            "--run.resume_override",
            "optim.iterations",
            "run.checkpoint_every",
        ]
    )
    signal.signal(signal.SIGINT, old)
    a = load_checkpoint(tmp_path / "full" / "checkpoints" / "last.pt")["model"]
    b = load_checkpoint(split / "checkpoints" / "last.pt")["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    la = [r["losses/loss_objective"] for r in read_metrics(tmp_path / "full") if "losses/loss_objective" in r]
    lb = [r["losses/loss_objective"] for r in read_metrics(split) if "losses/loss_objective" in r]
    assert la == lb and len(la) == 4


def test_none_strategy_conditions_every_sample_on_null():
    from dial_trl.collectors.multi_intent import assign_intents, intent_layout
    from dial_trl.intents import NULL_INTENT

    intents, sample = assign_intents("none", 3, 8, 16)
    assert intents.shape == (3, 16) and bool((intents == NULL_INTENT).all())
    assert sample[0].tolist() == list(range(16)) and intent_layout("none", 8, 16) == (1, 16)
