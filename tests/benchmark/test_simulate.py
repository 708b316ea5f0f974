"""Episodes of the highway-env scenarios (dial_trl/benchmark/simulate.py): the log's frame and rates, the same
episode for the same seed, and a hand-over to an external controller that drives the ego as told."""

import numpy as np
import pytest

from dial_trl.benchmark.scenarios import SCENARIOS
from dial_trl.benchmark.simulate import SIM_HZ, Simulation, simulate_episode, to_world


def test_the_world_frame_flips_highway_envs_y():
    assert to_world(np.array([[1.0, 2.0]])).tolist() == [[1.0, -2.0]]


@pytest.fixture(scope="module")
def merge_log():
    return simulate_episode(SCENARIOS["merge"], seed=123)


def test_a_logged_episode_is_recorded_at_20_hz_and_consistent(merge_log):
    log = merge_log
    assert log.num_steps == int(round(SCENARIOS["merge"].duration_s * SIM_HZ)) + 1
    assert log.ego.shape == (log.num_steps, 6) and log.others_xy.shape[:2] == (log.num_steps, log.others_size.shape[0])
    speed = np.hypot(log.ego[:, 4], log.ego[:, 5])
    assert np.allclose(speed, log.ego[:, 3], atol=1e-6)  # speed = |velocity|
    step = np.linalg.norm(np.diff(log.ego[:, :2], axis=0), axis=1)
    assert np.allclose(step, log.ego[1:, 3] / SIM_HZ, rtol=0.05, atol=0.02)  # it moved v / 20 Hz per step


def test_the_same_seed_gives_the_same_episode(merge_log):
    again = simulate_episode(SCENARIOS["merge"], seed=123)
    assert np.array_equal(again.ego, merge_log.ego) and np.array_equal(again.others_xy, merge_log.others_xy, True)


def test_after_a_hand_over_the_ego_follows_the_commands():
    sim = Simulation(SCENARIOS["merge"], seed=7)
    for _ in range(20):
        sim.advance()
    sim.take_over()
    v0 = float(sim.log().ego[-1, 3])
    for _ in range(20):  # 1 s of braking at 2 m/s², straight
        sim.advance({"steering": 0.0, "acceleration": -2.0})
    assert float(sim.log().ego[-1, 3]) == pytest.approx(max(v0 - 2.0, 0.0), abs=0.15)
