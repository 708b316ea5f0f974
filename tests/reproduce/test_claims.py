"""The paper's claims read against the noise (dial_trl/reproduce/claims.py), margins by hand."""

import math

import pytest

from dial_trl.reproduce.claims import intents_help_claim, multi_intent_claim, seed_margin


def test_seed_margins_by_hand():
    # unpaired: means 2 and 1, sample variances 1 and 1, se sqrt(1/3 + 1/3)
    d, se = seed_margin([1.0, 2.0, 3.0], [0.0, 1.0, 2.0])
    assert d == pytest.approx(1.0) and se == pytest.approx(math.sqrt(2 / 3))
    # paired: differences 1, 1, 1 have no spread
    assert seed_margin([1.0, 2.0, 3.0], [0.0, 1.0, 2.0], paired=True) == (1.0, 0.0)
    assert math.isnan(seed_margin([1.0], [0.0])[1])
    with pytest.raises(ValueError, match="as many seeds"):
        seed_margin([1.0, 2.0], [1.0], paired=True)


def test_verdicts_follow_two_standard_errors():
    assert "**holds**" in intents_help_claim([2.0, 2.1, 1.9], [1.0, 1.1, 0.9], paired=True)
    assert "**not shown here**" in intents_help_claim([1.0, 2.0, 0.5], [1.2, 1.1, 0.9], paired=True)
    assert "nominally" in intents_help_claim([2.0], [1.0])
    text = multi_intent_claim([5.0, 5.1, 4.9], {"random": [5.5, 5.6, 5.4], "gt": [4.9, 5.2, 5.0]}, paired=True)
    assert "**does not hold here**" in text and "random" in text.split("beat it")[0]
