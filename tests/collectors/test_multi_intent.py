"""The grouped collector: intent layouts per strategy (DIAL §3.2, §4.4)."""

import pytest
import torch
from tensordict import TensorDict

from dial_trl import keys
from dial_trl.collectors.multi_intent import MultiIntentCollector, assign_intents, split_group
from dial_trl.envs.scene_bandit import GT_INTENT, TOP_RATER_INTENT, SceneBanditEnv

from ..objectives.test_grpo import tiny_actor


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


@pytest.mark.parametrize(
    ("strategy", "k", "expected"), [("multi", 16, (8, 2)), ("multi", 8, (8, 1)), ("gt", 16, (1, 16))]
)
def test_the_collector_derives_s_from_the_envs_group_size(pool, strategy, k, expected):
    """K is given once (the env's group size) and C once (num_intents): S = K / C for multi, K for a single intent
    (DIAL §3.2, §4.4). The old default S = 2 made a single-intent collector on a K = 16 env an error."""
    assert split_group(strategy, 8, k) == expected
    env = SceneBanditEnv(pool, num_scenes=2, group_size=k)
    coll = MultiIntentCollector(env, tiny_actor(), strategy)
    assert (coll.num_intents if strategy == "multi" else 1, coll.samples_per_intent) == expected
    assert (
        torch.bincount(coll.next()[keys.SAMPLE_INDEX][0], minlength=expected[1]).tolist() == [expected[0]] * expected[1]
    )
    with pytest.raises(ValueError, match="cannot be split over C = 8"):
        split_group("multi", 8, 12)
    with pytest.raises(ValueError, match="cannot be split over C = 8"):
        MultiIntentCollector(SceneBanditEnv(pool, num_scenes=2, group_size=12), tiny_actor(), "multi")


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


def test_the_collector_takes_torchrl_frame_counts(pool):
    env = SceneBanditEnv(pool, 2, 16, lambda pred, *a, **k: torch.zeros(pred.shape[:2]))  # G·K = 32 samples a batch
    actor = tiny_actor()
    collector = MultiIntentCollector(env, actor, "multi", frames_per_batch=32, total_frames=64)
    assert (collector.frames_per_batch, collector.total_frames) == (32, 64)
    assert [b.batch_size for b in collector] == [torch.Size([2, 16])] * 2  # 64 frames: two batches, then it stops
    with pytest.raises(ValueError, match="frames_per_batch 16: a batch is one step"):
        MultiIntentCollector(env, actor, "multi", frames_per_batch=16)
    with pytest.warns(UserWarning, match="rounded up to 64"):
        assert MultiIntentCollector(env, actor, "multi", total_frames=40).total_batches == 2
    with pytest.warns(DeprecationWarning, match="total_frames"):
        assert MultiIntentCollector(env, actor, "multi", total_batches=3).total_frames == 96


def test_the_former_layout_names_warn_and_agree():
    from dial_trl.collectors import group_layout, intent_layout, intents_and_samples

    with pytest.warns(DeprecationWarning, match="split_group"):
        assert group_layout("multi", 8, 16) == split_group("multi", 8, 16) == (8, 2)
    with pytest.warns(DeprecationWarning, match="intents_and_samples"):
        assert intent_layout("gt", 8, 16) == intents_and_samples("gt", 8, 16) == (1, 16)
