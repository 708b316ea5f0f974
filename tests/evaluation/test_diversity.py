"""Diversity metrics of DIAL Table 3 (dial_trl/evaluation/diversity.py), recomputed here from the decodes."""

import itertools

import pytest
import torch

from dial_trl import keys
from dial_trl.envs import synthetic_scenes
from dial_trl.evaluation.diversity import diversity_metrics, score_proposals
from dial_trl.policy.deployment import ode_decode
from dial_trl.policy.model import FlowPolicy
from dial_trl.policy.normalizer import Normalizer


def test_d1_d2_and_d3_from_the_eight_intent_decodes_by_hand():
    scenes = synthetic_scenes(3)
    torch.manual_seed(0)
    norm = Normalizer.fit(scenes[keys.ACTION], scenes[keys.STATE], scenes[keys.INIT_SPEED])
    policy = FlowPolicy(norm, dim=32, encoder_depth=1, head_depth=1, heads=2).eval()
    out = diversity_metrics(policy, scenes, num_steps=3)
    every = torch.arange(8).expand(3, -1).contiguous()
    decodes = ode_decode(policy, scenes, every, cfg_weight=1.0, num_steps=3)  # [3, 8, 20, 2]
    pairs = [
        float((decodes[f, i] - decodes[f, j]).norm(dim=-1).mean())
        for f in range(3)
        for i, j in itertools.combinations(range(8), 2)
    ]
    assert out["D1"] == pytest.approx(sum(pairs) / len(pairs), rel=1e-5)
    scores = score_proposals(scenes, decodes).double()
    d2 = sum(float(scores[f].std(unbiased=False)) for f in range(3)) / 3
    assert out["D2"] == pytest.approx(d2, rel=1e-6)
    assert out["D3@16"] >= out["D3@1"] and out["gap"] == pytest.approx(out["D3@16"] - out["D3@1"])
