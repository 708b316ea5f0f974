"""Closed-loop episode metrics (dial_trl/reproduce/closed_loop/metrics.py) on episodes written by hand, checked
against values worked out from the definitions in the module doc."""

import math

import numpy as np
import pytest

from dial_trl.benchmark.simulate import SIM_HZ, EpisodeLog
from dial_trl.reproduce.closed_loop.metrics import TTC_CAP_S, aggregate, kinematics, min_time_to_collision


def _log(ego: np.ndarray, others: np.ndarray, sizes=((5.0, 2.0),)) -> EpisodeLog:
    return EpisodeLog(
        scenario="hand",
        seed=0,
        ego=ego,
        others_xy=others,
        others_heading=np.zeros(others.shape[:2]),
        others_size=np.array(sizes, dtype=float),
        ego_size=(5.0, 2.0),
        style={},
        road=None,
    )


def _straight(n: int, speed: float, accel: float = 0.0, yaw_rate: float = 0.0) -> np.ndarray:
    t = np.arange(n) / SIM_HZ
    v = speed + accel * t
    x = speed * t + 0.5 * accel * t**2
    heading = yaw_rate * t
    return np.stack([x, np.zeros(n), heading, v, v * np.cos(heading), v * np.sin(heading)], axis=1)


def test_time_to_collision_with_the_vehicle_ahead_in_the_corridor():
    """Ego at 10 m/s, a car 30 m ahead at 5 m/s in its lane: the bumper gap is 30 − 5 t − 5 (half lengths 2.5 +
    2.5), the closing speed 5 m/s, so TTC = (25 − 5 t) / 5, smallest at the last step. A slower car 10 m ahead
    but 4 m to the side (lateral gap 4 − 2 = 2 m > 0.5 m) is outside the corridor and does not count."""
    n = 41  # 2 s
    t = np.arange(n) / SIM_HZ
    ahead = np.stack([30.0 + 5.0 * t, np.zeros(n)], axis=1)
    beside = np.stack([10.0 + 1.0 * t, np.full(n, 4.0)], axis=1)
    log = _log(_straight(n, 10.0), np.stack([ahead, beside], axis=1), sizes=((5.0, 2.0), (5.0, 2.0)))
    assert min_time_to_collision(log, 1, n - 1) == pytest.approx((25.0 - 5.0 * t[-1]) / 5.0, rel=1e-9)
    alone = _log(_straight(n, 10.0), beside[:, None, :])
    assert min_time_to_collision(alone, 1, n - 1) == TTC_CAP_S  # nothing in the corridor: the cap


def test_kinematics_of_constant_acceleration_and_a_steady_turn():
    """v = 10 + 2 t: the 4 Hz accelerations are all 2 m/s², so the jerk is 0. A steady yaw rate ω gives a lateral
    acceleration v · ω at each 4 Hz sample but the last."""
    n = 61  # 3 s
    jerk, lat = kinematics(_log(_straight(n, 10.0, accel=2.0), np.full((n, 1, 2), np.nan)), 0, n - 1)
    assert jerk == pytest.approx(0.0, abs=1e-9) and lat == pytest.approx(0.0, abs=1e-12)
    omega = 0.1
    _, lat = kinematics(_log(_straight(n, 10.0, yaw_rate=omega), np.full((n, 1, 2), np.nan)), 0, n - 1)
    assert lat == pytest.approx(10.0 * omega, rel=1e-9)  # constant speed: every sample's v is 10
    assert all(math.isnan(x) for x in kinematics(_log(_straight(5, 1.0), np.zeros((5, 1, 2))), 0, 4))


def test_aggregate_means_and_standard_errors_by_hand():
    eps = [
        {"collision": 1.0, "progress_m": 10.0, "time_to_collision_s": 2.0},
        {"collision": 0.0, "progress_m": 20.0, "time_to_collision_s": math.nan},
        {"collision": 0.0, "progress_m": 30.0},
        {"collision": 1.0, "progress_m": 40.0, "time_to_collision_s": 4.0},
    ]
    out = aggregate(eps)
    assert out["collision"]["mean"] == 0.5 and out["collision"]["se"] == pytest.approx(math.sqrt(1 / 3) / 2)
    assert out["progress_m"]["mean"] == 25.0 and out["progress_m"]["se"] == pytest.approx(math.sqrt(500 / 3) / 2)
    ttc = out["time_to_collision_s"]  # defined on two episodes only: sd of (2, 4) is √2, se 1
    assert (ttc["mean"], ttc["n"]) == (3.0, 2) and ttc["se"] == pytest.approx(1.0)
    assert out["plan_rfs"]["n"] == 0 and math.isnan(out["plan_rfs"]["mean"])
    assert out["episodes"]["n"] == 4
