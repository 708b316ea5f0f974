"""Intent vocabulary and the rule-based labeler (DIAL §3.1): one canonical trajectory per intent, signs, edges."""

import math

import pytest
import torch

from dial_trl.intents import (
    INTENT_NAMES,
    NULL_INTENT,
    NUM_INTENTS,
    Intent,
    intent_histogram,
    label_intents,
    trajectory_features,
)

T = torch.arange(1, 21, dtype=torch.float32) * 0.25  # 0.25 … 5 s


def straight(v0, v1=None):
    v1 = v0 if v1 is None else v1
    a = (v1 - v0) / 5.0
    x = v0 * T + 0.5 * a * T**2
    return torch.stack([x, torch.zeros_like(x)], -1)


def lane_change(v=12.0, shift=3.5):
    x = v * T
    # smooth lateral move over 0 … 4 s, then hold
    s = torch.clamp(T / 4.0, max=1.0)
    y = shift * (10 * s**3 - 15 * s**4 + 6 * s**5)
    return torch.stack([x, y], -1)


def arc(v, total_angle):
    """Constant speed, constant yaw rate: heading goes 0 → total_angle over 5 s."""
    n = 400
    dt = 5.0 / n
    psi = torch.linspace(0, total_angle, n + 1)[1:]
    xs = torch.cumsum(v * dt * torch.cos(psi), 0)
    ys = torch.cumsum(v * dt * torch.sin(psi), 0)
    idx = torch.arange(1, 21) * (n // 20) - 1
    return torch.stack([xs[idx], ys[idx]], -1)


def label(traj, v0):
    return Intent(int(label_intents(traj[None], torch.tensor([v0]))[0]))


def test_vocabulary_matches_the_paper():
    assert [i.value for i in Intent] == list(range(9))
    assert NUM_INTENTS == 8 and NULL_INTENT == 8 and len(INTENT_NAMES) == 8
    assert Intent.LANE_CHANGE_LEFT == 1 and Intent.U_TURN == 5 and Intent.DECELERATE == 7


@pytest.mark.parametrize(
    "traj,v0,want",
    [
        (straight(12.0), 12.0, Intent.CRUISE),
        (lane_change(12.0, 3.5), 12.0, Intent.LANE_CHANGE_LEFT),
        (lane_change(12.0, -3.5), 12.0, Intent.LANE_CHANGE_RIGHT),
        (arc(8.0, math.pi / 2), 8.0, Intent.TURN_LEFT),
        (arc(8.0, -math.pi / 2), 8.0, Intent.TURN_RIGHT),
        (arc(5.0, math.pi), 5.0, Intent.U_TURN),
        (arc(5.0, -math.pi), 5.0, Intent.U_TURN),
        (straight(5.0, 15.0), 5.0, Intent.ACCELERATE),
        (straight(15.0, 5.0), 15.0, Intent.DECELERATE),
    ],
)
def test_canonical_trajectory_per_intent(traj, v0, want):
    assert label(traj, v0) == want


def test_plus_y_is_left():
    f = trajectory_features(lane_change(12.0, 3.5)[None], torch.tensor([12.0]))
    assert f["lateral_shift"].item() == pytest.approx(3.5, abs=0.3)
    f = trajectory_features(arc(8.0, math.pi / 2)[None], torch.tensor([8.0]))
    assert f["heading_change"].item() == pytest.approx(math.pi / 2, abs=0.05)


def test_following_a_curved_lane_is_not_a_lane_change():
    # 30° of road curvature at highway speed: large y offset, but on the arc.
    assert label(arc(20.0, math.radians(30)), 20.0) == Intent.CRUISE


def test_turn_has_priority_over_speed_change():
    traj = arc(8.0, math.pi / 2) * 0.6  # slows down while turning
    assert label(traj, 8.0) == Intent.TURN_LEFT


def test_stopped_vehicle_is_cruise_even_with_noise():
    g = torch.Generator().manual_seed(0)
    noisy = torch.randn(20, 2, generator=g) * 0.05
    assert label(noisy, 0.0) == Intent.CRUISE


def test_very_slow_creep_is_not_a_turn():
    creep = arc(0.4, math.pi / 2)  # 2 m path: below the maneuver minimum
    assert label(creep, 0.4) == Intent.CRUISE


def test_stopping_from_speed_is_decelerate():
    x = torch.clamp(8.0 * T - 0.8 * T**2, max=20.0)
    x = torch.where(T > 5.0, x, x)  # reaches 20 m at 5 s
    traj = torch.stack([x, torch.zeros_like(x)], -1)
    assert label(traj, 8.0) == Intent.DECELERATE


def test_noisy_lane_change_is_still_a_lane_change():
    g = torch.Generator().manual_seed(1)
    traj = lane_change(15.0, -3.6) + torch.randn(20, 2, generator=g) * 0.05
    assert label(traj, 15.0) == Intent.LANE_CHANGE_RIGHT


def test_highway_speed_jitter_stays_cruise():
    assert label(straight(30.0, 28.5), 30.0) == Intent.CRUISE  # 1.5 m/s < max(2, 3) m/s


def test_vectorised_batch_matches_one_by_one():
    batch = torch.stack([straight(12.0), lane_change(), arc(8.0, -math.pi / 2), straight(5.0, 15.0)])
    v0 = torch.tensor([12.0, 12.0, 8.0, 5.0])
    got = label_intents(batch, v0)
    assert got.tolist() == [label(batch[i], float(v0[i])) for i in range(4)]
    assert got.dtype == torch.long


def test_bad_input_raises():
    with pytest.raises(ValueError):
        label_intents(torch.zeros(3, 20), torch.zeros(3))
    with pytest.raises(ValueError):
        label_intents(torch.zeros(3, 20, 2), torch.zeros(2))
    with pytest.raises(ValueError):
        label_intents(torch.full((1, 20, 2), float("nan")), torch.zeros(1))


def test_histogram_fractions_sum_to_one():
    h = intent_histogram(torch.tensor([0, 0, 1, 7]))
    assert h["cruise"] == 0.5 and h["decelerate"] == 0.25 and sum(h.values()) == pytest.approx(1.0)


def test_implied_route_of_each_intent_by_hand():
    from dial_trl.intents import Route, implied_route

    intents = torch.arange(9)  # the eight intents and NULL
    got = implied_route(intents, torch.full((9,), int(Route.GO_STRAIGHT)))
    s, left, right = int(Route.GO_STRAIGHT), int(Route.GO_LEFT), int(Route.GO_RIGHT)
    assert got.tolist() == [s, s, s, left, right, left, s, s, s]
    mixed = implied_route(torch.tensor([[0], [4]]), torch.tensor([[left], [left]]))  # keeps shape and its own route
    assert mixed.tolist() == [[left], [right]]
