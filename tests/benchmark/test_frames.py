"""Frames cut from a logged episode (dial_trl/benchmark/frames.py): where frames can be cut, the routing command,
the logged future, and the ego-frame history of a straight drive, each by hand."""

from types import SimpleNamespace

import numpy as np
import pytest

from dial_trl import keys
from dial_trl.benchmark.frames import frame_steps, future_world, make_observation, route_command_from_headings
from dial_trl.benchmark.simulate import SIM_HZ, EpisodeLog
from dial_trl.intents import Route


def _drive(n: int, speed: float = 10.0, heading: float = np.pi / 4) -> EpisodeLog:
    """A straight drive at constant speed along ``heading`` from the origin; one absent other vehicle."""
    t = np.arange(n) / SIM_HZ
    d = np.array([np.cos(heading), np.sin(heading)])
    xy = speed * t[:, None] * d
    ego = np.column_stack([xy, np.full(n, heading), np.full(n, speed), np.tile(speed * d, (n, 1))])
    return EpisodeLog(
        scenario="hand",
        seed=0,
        ego=ego,
        others_xy=np.full((n, 1, 2), np.nan),
        others_heading=np.full((n, 1), np.nan),
        others_size=np.array([[5.0, 2.0]]),
        ego_size=(5.0, 2.0),
        style={},
        road=None,
    )


def test_frames_are_cut_after_4_s_of_past_with_5_s_of_future_every_half_second():
    steps = frame_steps(_drive(400))  # 20 s at 20 Hz: steps 0 ... 399
    assert steps == list(range(80, 300, 10))  # first at 4 s; the last leaves 100 steps (5 s) after it


def test_the_routing_command_reads_the_net_heading_change():
    assert route_command_from_headings([0.0, 0.5, 1.0]) == Route.GO_LEFT  # +57°
    assert route_command_from_headings([0.0, -1.0]) == Route.GO_RIGHT
    assert route_command_from_headings([0.0, 0.7]) == Route.GO_STRAIGHT  # +40°: under 45°
    assert route_command_from_headings([3.1, -3.1]) == Route.GO_STRAIGHT  # across ±π: +0.08 rad, not −6.2


def test_the_logged_future_is_every_quarter_second_for_5_s():
    log = _drive(300)
    fut = future_world(log, 100)
    assert fut.shape == (20, 2)
    assert np.allclose(fut, log.ego[[100 + 5 * k for k in range(1, 21)], :2])


def test_a_straight_drive_seen_from_the_ego():
    """At 10 m/s along 45°: in the ego frame the past positions are (−10 · (3.75 − 0.25 k), 0), the velocity
    (10, 0), no acceleration, and the speed 10."""
    obs = make_observation(_drive(300), SimpleNamespace(lanes={}), 150, int(Route.GO_STRAIGHT))
    state = obs[keys.STATE]
    assert state.shape == (16, 6) and state.dtype == np.float32
    past_t = 3.75 - 0.25 * np.arange(16)
    assert np.allclose(state[:, 0], -10.0 * past_t, atol=1e-4) and np.allclose(state[:, 1], 0.0, atol=1e-4)
    assert np.allclose(state[:, 2:4], [10.0, 0.0], atol=1e-4) and np.allclose(state[:, 4:6], 0.0, atol=1e-3)
    assert obs[keys.INIT_SPEED].tolist() == pytest.approx([10.0])
    assert obs[keys.ROUTE].tolist() == [int(Route.GO_STRAIGHT)] and obs[keys.BEV].shape == (64, 64, 3)
    with pytest.raises(ValueError, match="no full 3.75 s past"):
        make_observation(_drive(300), SimpleNamespace(lanes={}), 50, 1)
