"""Trajectory tracking (dial_trl/reproduce/closed_loop/controller.py) on plans written by hand: a straight plan
at its own speed needs no command, the PI term by hand, pure pursuit on a circle steers for its curvature
(κ = 1/R, the bicycle's δ = atan(2 tan asin(κ ℓ / 2))), and braking never reverses."""

import math

import numpy as np
import pytest

from dial_trl.reproduce.closed_loop.controller import WAYPOINT_DT, TrackingController

T = np.arange(1, 21) * WAYPOINT_DT


def test_a_straight_plan_at_its_own_speed_needs_no_command():
    c = TrackingController()
    c.set_plan(np.stack([10.0 * T, np.zeros(20)], 1), np.zeros(2))
    assert c.reference_speed(0.0) == pytest.approx((10.0, 0.0))
    out = c.action(0.0, np.zeros(2), 0.0, 10.0, 5.0)
    assert out == pytest.approx({"steering": 0.0, "acceleration": 0.0})


def test_the_speed_error_by_hand():
    """v_ref 10, v 8: a = 0 + k_p · 2 + k_i · (2 · Δt) = 1.5 · 2 + 0.2 · 0.1 on the first step."""
    c = TrackingController()
    c.set_plan(np.stack([10.0 * T, np.zeros(20)], 1), np.zeros(2))
    assert c.action(0.0, np.zeros(2), 0.0, 8.0, 5.0)["acceleration"] == pytest.approx(3.0 + 0.02)


def test_pure_pursuit_on_a_circle_steers_for_its_curvature():
    r, v, length = 50.0, 10.0, 5.0
    theta = v * T / r  # the plan: a left circle of radius r through the origin, heading +x
    c = TrackingController()
    c.set_plan(np.stack([r * np.sin(theta), r * (1 - np.cos(theta))], 1), np.zeros(2))
    delta = c.steering(np.zeros(2), 0.0, v, length)
    expected = math.atan(2 * math.tan(math.asin(length / (2 * r))))
    assert delta == pytest.approx(expected, rel=0.02)  # the waypoints are chords of the circle: ~1%


def test_braking_stops_at_a_standstill_and_never_reverses():
    c = TrackingController(speed_kp=100.0)
    c.set_plan(np.zeros((20, 2)), np.zeros(2))  # a stop: v_ref 0 and no path
    out = c.action(0.0, np.zeros(2), 0.0, 0.05, 5.0)
    assert out["steering"] == 0.0
    assert out["acceleration"] == pytest.approx(-0.05 / 0.05)  # -v / dt, not k_p · (0 − v) = −5


def test_bad_plans_and_settings_are_refused():
    c = TrackingController()
    with pytest.raises(RuntimeError, match="no plan"):
        c.reference_speed(0.0)
    with pytest.raises(ValueError, match="20 finite"):
        c.set_plan(np.zeros((19, 2)), np.zeros(2))
    with pytest.raises(ValueError, match="ordered"):
        TrackingController(accel_min=1.0)
