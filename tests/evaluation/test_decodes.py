"""The deployed decode, decomposed (dial_trl/evaluation/decodes.py)."""

import pytest
import torch

from dial_trl import keys
from dial_trl.data import load_benchmark
from dial_trl.evaluation.decodes import DECODES, classifier_accuracy, decode_scores, refit_classifier
from dial_trl.intents import NULL_INTENT
from dial_trl.policy.deployment import ode_decode
from dial_trl.policy.normalizer import Normalizer
from dial_trl.rewards.rfs import rater_feedback_score
from dial_trl.runtime.policy_io import make_policy

CFG = {"dim": 32, "encoder_depth": 1, "head_depth": 1, "heads": 2, "image_keys": [keys.BEV]}


@pytest.fixture(scope="module")
def setup(smoke_benchmark):
    pool = load_benchmark(smoke_benchmark, (keys.BEV,)).pool.frames
    torch.manual_seed(0)
    return make_policy(CFG, Normalizer.identity()), pool


def _rfs(pool, traj):
    return rater_feedback_score(
        traj, pool[keys.RATER_TRAJECTORIES], pool[keys.RATER_SCORES], pool[keys.INIT_SPEED].reshape(-1)
    ).score.double()


def test_each_decode_is_the_ode_mode_of_its_intent_and_weight(setup):
    """Every decode equals the zero-noise ODE decode of the intent and weight the module doc names for it, scored
    with the standard RFS; a refit of zero steps is the model's own classifier."""
    policy, pool = setup
    same = refit_classifier(policy, pool, steps=0)
    out = decode_scores(policy, pool, num_steps=3, cfg_weight=1.5, refit=same)
    assert set(DECODES) <= set(out)
    logged = pool[keys.INTENT].reshape(-1, 1).long()
    null = torch.full_like(logged, NULL_INTENT)
    with torch.no_grad():
        guess = policy.intent_logits(policy.encode({k: pool[k] for k in policy.observation_keys})).argmax(-1)[:, None]
    by_hand = {
        "oracle": ode_decode(policy, pool, logged, cfg_weight=1.5, num_steps=3)[:, 0],
        "null": ode_decode(policy, pool, null, cfg_weight=1.0, num_steps=3)[:, 0],
        "classifier": ode_decode(policy, pool, guess, cfg_weight=1.5, num_steps=3)[:, 0],
        "classifier_w1": ode_decode(policy, pool, guess, cfg_weight=1.0, num_steps=3)[:, 0],
    }
    for name, traj in by_hand.items():
        torch.testing.assert_close(out[name], _rfs(pool, traj), atol=1e-5, rtol=0, msg=name)
    torch.testing.assert_close(out["refit"], out["classifier"])
    assert out["accuracy/classifier"].tolist() == (guess[:, 0] == logged[:, 0]).double().tolist()


def test_the_refit_classifier_learns_its_frames_and_leaves_the_policy_alone(setup):
    policy, pool = setup
    before = {k: v.clone() for k, v in policy.state_dict().items()}
    head = refit_classifier(policy, pool, steps=300, lr=1e-2)
    assert all(torch.equal(before[k], v) for k, v in policy.state_dict().items())
    assert classifier_accuracy(policy, pool, head) == 1.0  # a dozen frames are memorised
    assert classifier_accuracy(policy, pool, head) >= classifier_accuracy(policy, pool)


def test_bad_requests_are_refused(setup):
    policy, pool = setup
    with pytest.raises(ValueError, match="unknown decode"):
        decode_scores(policy, pool, decodes=("classifier", "greedy"))
    with pytest.raises(ValueError, match="refit classifier"):
        decode_scores(policy, pool, decodes=("refit",))
    only_null = decode_scores(policy, pool, num_steps=2, unconditional=True)
    assert set(only_null) == {"null"}  # ordinary SFT has one decode
    with pytest.raises(ValueError, match="steps"):
        refit_classifier(policy, pool, steps=-1)
