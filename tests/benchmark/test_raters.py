"""The rule-based raters (dial_trl/benchmark/raters.py): the blend, the speed profiles and the selection of the
three shown candidates, each against the module doc's rule worked out by hand."""

import numpy as np
import pytest

from dial_trl.benchmark.raters import Candidate, _distance_profile, _quintic, select_raters


def test_the_blend_is_the_smooth_quintic_from_0_to_1():
    x = np.array([-0.5, 0.0, 0.5, 1.0, 2.0])
    assert _quintic(x).tolist() == [0.0, 0.0, 0.5, 1.0, 1.0]  # clamped outside [0, 1], symmetric at the middle
    h = 1e-6  # zero slope at both ends: no lateral jerk at the start or end of a lane change
    assert abs(_quintic(np.array([h]))[0]) < 1e-12 and abs(1 - _quintic(np.array([1 - h]))[0]) < 1e-12


def test_speed_profiles_integrate_at_20_hz_and_stop_at_a_standstill():
    """Constant speed: s = v · t at each 0.25 s waypoint. Braking at −3.5 m/s² from 5 m/s: the speed is clamped at
    0, so the distance stops growing (5 m/s reaches 0 after 1.43 s, about 3.6 m at the 20 Hz steps)."""
    assert _distance_profile(8.0, 0.0, 30.0) == pytest.approx(8.0 * np.arange(1, 21) * 0.25)
    stop = _distance_profile(5.0, -3.5, 30.0)
    assert len(stop) == 20 and np.all(np.diff(stop) >= 0)
    assert stop[-1] == stop[6]  # still from 1.75 s on
    v = np.clip(5.0 - 3.5 * 0.05 * np.arange(1, 101), 0, None)  # the same integration written out
    assert stop[-1] == pytest.approx(float(np.sum(v) * 0.05))
    assert _distance_profile(20.0, 2.0, 25.0)[-1] <= 25.0 * 5.0  # capped at v_max


def _cand(name, y, score, intent):
    world = np.stack([np.arange(1, 21) * 2.0, np.full(20, float(y))], 1)
    return Candidate(name, world, (), score=score, intent=intent)


def test_the_best_then_the_best_of_another_intent_then_a_third_intent():
    cands = [
        _cand("keep", 0.0, 9.0, 0),
        _cand("keep-copy", 0.3, 8.9, 0),  # within 1 m of the best: merged away
        _cand("keep-slow", 1.5, 8.0, 0),  # 1.5 m from the best, 2 m from "left": both kept
        _cand("left", 3.5, 7.0, 1),
        _cand("right", -3.5, 5.0, 2),
    ]
    first, second, third = select_raters(cands, np.random.default_rng(0))
    assert (first.name, second.name, third.name) == ("keep", "left", "right")


def test_with_one_intent_the_second_is_the_best_far_enough_away():
    cands = [_cand("a", 0.0, 9.0, 0), _cand("b", 2.0, 8.5, 0), _cand("c", 5.0, 8.0, 0)]
    first, second, third = select_raters(cands, np.random.default_rng(0))
    assert (first.name, second.name, third.name) == ("a", "c", "b")  # b ends 2 m away, c 5 m (>= 3 m)
