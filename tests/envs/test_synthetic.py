"""Synthetic scenes (dial_trl/envs/synthetic.py): the frame schema's shapes, the same scenes for the same seed,
speeds in range, raters driving ahead at 0.8-1.2 x the initial speed, given rater scores broadcast."""

import torch

from dial_trl import keys
from dial_trl.envs.synthetic import synthetic_scenes


def test_shapes_seed_speeds_and_raters():
    scenes = synthetic_scenes(6, seed=3, speed_range=(5.0, 10.0))
    assert scenes.batch_size == torch.Size([6])
    assert scenes[keys.RATER_TRAJECTORIES].shape == (6, 3, 20, 2) and scenes[keys.STATE].shape == (6, 16, 6)
    assert (synthetic_scenes(6, seed=3, speed_range=(5.0, 10.0)) == scenes).all()
    assert not torch.equal(synthetic_scenes(6, seed=4)[keys.STATE], scenes[keys.STATE])
    v = scenes[keys.INIT_SPEED][:, 0]
    assert ((v >= 5.0) & (v <= 10.0)).all()
    x5 = scenes[keys.RATER_TRAJECTORIES][..., -1, 0]  # forward position at 5 s
    assert ((x5 >= 0.8 * 5 * v[:, None] - 1e-4) & (x5 <= 1.2 * 5 * v[:, None] + 1e-4)).all()
    assert torch.equal(scenes[keys.ACTION], scenes[keys.RATER_TRAJECTORIES][:, 0])  # the logged future: rater 1
    scores = scenes[keys.RATER_SCORES]
    assert ((scores >= 0) & (scores <= 10) & (scores == scores.round())).all()


def test_given_rater_scores_are_broadcast_to_every_scene():
    scenes = synthetic_scenes(4, rater_scores=torch.tensor([9.0, 5.0, 1.0]))
    assert scenes[keys.RATER_SCORES].tolist() == [[9.0, 5.0, 1.0]] * 4
