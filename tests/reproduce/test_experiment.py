"""The decisive experiment's rules (dial_trl/reproduce/experiment.py), applied by hand."""

import pytest

from dial_trl.reproduce.experiment import choose, end_gain, learns, paired_gain, setting_name


def test_paired_gain_by_hand():
    # differences 1, 2, 3: mean 2, sd 1, se 1/sqrt(3), t(2) interval 2 +- 4.3027/sqrt(3)
    g = paired_gain([5.0, 5.0, 5.0], [6.0, 7.0, 8.0])
    assert g["mean"] == pytest.approx(2.0) and g["se"] == pytest.approx(3**-0.5)
    assert g["low"] == pytest.approx(2 - 4.302653 / 3**0.5, abs=1e-5)
    assert not learns(g)  # 2 - 2.484 < 0: three scenes this spread do not resolve it
    assert learns(paired_gain([5.0, 5.0, 5.0], [6.9, 7.0, 7.1]))
    assert not learns(paired_gain([5.0, 5.0, 5.0], [4.0, 7.0, 5.5]))
    with pytest.raises(ValueError, match="same scenes"):
        paired_gain([1.0], [1.0, 2.0])


def test_the_rule_takes_the_largest_gain_and_breaks_ties_by_preference():
    gains = {"a": {"mean": 1.0, "se": 0.3}, "b": {"mean": 0.8, "se": 0.2}, "c": {"mean": 0.5, "se": 0.1}}
    assert choose(gains, ["a", "b", "c"]) == "a"
    assert choose(gains, ["c", "b", "a"]) == "b"  # b is within one of a's standard errors; c is not
    with pytest.raises(ValueError, match="preference"):
        choose(gains, ["a", "b"])


def test_end_gain_reads_the_last_checkpoint_against_its_own_start():
    sft = {"name": "sft", "checkpoints": {"last": "s1"}, "decodes": {"last": {"held_out": {"null": [1.0, 2.0]}}}}
    run = {
        "name": "run",
        "parent": {"name": "sft", "sha256": "s1"},
        "decodes": {"last": {"held_out": {"null": [2.0, 2.5]}}},
    }
    assert end_gain(run, sft, "null")["mean"] == pytest.approx(0.75)
    with pytest.raises(KeyError, match="classifier"):
        end_gain(run, sft, "classifier")
    with pytest.raises(ValueError, match="did not start"):
        end_gain({**run, "parent": {"name": "sft", "sha256": "other"}}, sft, "null")
    assert setting_name(5e-6, "main", 1.0) == "lr5e-06-main-w1"
