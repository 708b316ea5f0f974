"""Padding raters count once in the training reward, from the converter to the env."""

import math

import numpy as np
import pytest
import torch

from dial_trl import keys
from dial_trl.envs.scene_bandit import SceneBanditEnv
from dial_trl.rewards.rfs import make_reward_fn, pad_rater_trajectories, shaped_rfs
from dial_trl.wod.synthetic import straight


def test_padding_raters_are_weighted_once_in_the_training_reward():
    v = 8.0
    keep, lane = straight(v), straight(v, y=3.5)
    padded = pad_rater_trajectories([[keep, lane]], [[9.0, 5.0]])
    assert padded.mask.tolist() == [[True, True, False]] and padded.scores.tolist() == [[9.0, 5.0, 5.0]]
    pred = torch.as_tensor(lane, dtype=torch.float32)[None, None]  # [G=1, K=1]: on the 5-rated rater
    # the reference: the same formula over the two real raters, no padding at all
    two = shaped_rfs(
        pred[0],
        torch.as_tensor(np.stack([keep, lane]), dtype=torch.float32)[None],
        torch.tensor([[9.0, 5.0]]),
        torch.tensor([v]),
        aggregation="softmax",
        temperature=0.3,
    ).score
    w5 = math.exp(0.3 * 5) / (math.exp(0.3 * 9) + math.exp(0.3 * 5))
    assert float(two) == pytest.approx(
        5 * w5
        + 9
        * (1 - w5)
        * float(
            shaped_rfs(
                pred[0],
                torch.as_tensor(keep, dtype=torch.float32)[None, None],
                torch.tensor([[1.0]]),
                torch.tensor([v]),
                aggregation="max",
                temperature=0.0,
                floor=False,
            ).score
        ),
        rel=1e-5,
    )
    scenes = {
        keys.STATE: torch.zeros(1, 16, 6),
        keys.INIT_SPEED: torch.tensor([[v]]),
        keys.ROUTE: torch.zeros(1, 1, dtype=torch.long),
        keys.BEV: torch.zeros(1, 3, 64, 64, dtype=torch.uint8),
        keys.ACTION: torch.as_tensor(keep, dtype=torch.float32)[None],
        keys.RATER_TRAJECTORIES: padded.trajectories,
        keys.RATER_SCORES: padded.scores,
        keys.RATER_MASK: padded.mask,
    }
    from tensordict import TensorDict

    env = SceneBanditEnv(TensorDict(scenes, batch_size=[1]), 1, 1, make_reward_fn("main"))
    td = env.reset()
    td["action"] = pred
    reward = env.step(td)["next", "reward"]
    assert float(reward) == pytest.approx(float(two), rel=1e-6)
    unmasked = make_reward_fn("main")(pred, padded.trajectories, padded.scores, torch.tensor([v]))
    assert float(unmasked) != pytest.approx(float(two), rel=1e-3)  # what padding did before: 5 counted twice
