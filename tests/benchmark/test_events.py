"""The long-tail benchmark's rare events happen, checked from the recorded log alone (positions of the vehicles
over time), not from the generator's own bookkeeping; and the default benchmark does not change."""

import dataclasses

import numpy as np
import pytest

from dial_trl.benchmark.build import PRESETS, make_tasks
from dial_trl.benchmark.episodes import SequenceTask, make_sequence
from dial_trl.benchmark.scenarios import ROUTINE_WEIGHTS, SCENARIOS
from dial_trl.benchmark.simulate import SIM_HZ, simulate_episode

#: A seed of each scenario whose event happens (the generators fire in most but not all episodes) and whose driver
#: keeps its lane (seed 1: dial_trl.benchmark.events.KEEPS_LANE_SHARE), so the geometry at the event is unambiguous.
SEEDS = {"stalled": 1, "lead_brake": 1, "cut_in": 1}


def ego_frame(log, step: int, xy: np.ndarray) -> np.ndarray:
    """World points → the ego's frame at ``step`` (+x forward, +y left)."""
    x, y, h = log.ego[step, 0], log.ego[step, 1], log.ego[step, 2]
    d = np.asarray(xy) - np.array([x, y])
    c, s = np.cos(h), np.sin(h)
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)


def speed(log, j: int) -> np.ndarray:
    """Speed of vehicle ``j`` at every step, from its recorded positions (m/s)."""
    return np.linalg.norm(np.diff(log.others_xy[:, j], axis=0), axis=-1) * SIM_HZ


@pytest.fixture(scope="module")
def logs():
    return {kind: simulate_episode(SCENARIOS[f"lt_{kind}"], seed) for kind, seed in SEEDS.items()}


def test_a_stalled_vehicle_stands_in_the_ego_lane_ahead(logs):
    log = logs["stalled"]
    j, step = log.event.vehicle_index, log.event.step
    assert step >= 4 * SIM_HZ  # after the first frame's 4 s of history
    assert speed(log, j).max() < 1e-6  # it never moves
    rel = ego_frame(log, step, log.others_xy[step, j])
    assert 0.0 < rel[0] <= 100.0 and abs(rel[1]) < 2.0  # ahead, in the ego's lane, when the event is logged
    rel0 = ego_frame(log, 0, log.others_xy[0, j])
    assert rel0[0] > 150.0 and abs(rel0[1]) < 2.0  # beyond the view at the start, in the ego's lane
    assert log.style["keeps_lane"] == 1.0 and log.ego[-1, 3] < 0.25 * log.ego[:, 3].max()  # it brakes behind it


def test_the_lead_vehicle_brakes_hard_to_a_standstill(logs):
    log = logs["lead_brake"]
    j, step = log.event.vehicle_index, log.event.step
    v = speed(log, j)
    rel = ego_frame(log, step, log.others_xy[step, j])
    assert 0.0 < rel[0] <= 60.0 and abs(rel[1]) < 2.0
    assert v[step - 1] > 10.0 and v[step + 4 * SIM_HZ :].max() < 0.5  # moving, then stopped within 4 s
    decel = (v[step] - v[step + SIM_HZ]) / 1.0
    assert decel > 4.0  # m/s² over the first second


def test_the_cut_in_vehicle_moves_from_a_neighbour_lane_into_the_ego_lane_close_ahead(logs):
    log = logs["cut_in"]
    j, step = log.event.vehicle_index, log.event.step
    before = ego_frame(log, step, log.others_xy[step, j])
    after = ego_frame(log, step, log.others_xy[step + 3 * SIM_HZ, j])  # in the same (event-time) frame
    ego_after = ego_frame(log, step, log.ego[step + 3 * SIM_HZ, :2])
    assert 3.0 <= before[0] <= 20.0 and 2.5 <= abs(before[1]) <= 5.5  # close ahead, one lane over
    assert abs(after[1] - ego_after[1]) < 1.5 or abs(after[1]) < 1.0  # in the ego's lane 3 s later


@pytest.mark.parametrize("kind", sorted(SEEDS))
def test_the_pool_frame_of_an_event_scene_is_taken_at_the_event(kind, logs):
    task = SequenceTask(f"x-{kind}", f"lt_{kind}", SEEDS[kind], labelled=True)
    data = make_sequence(task)
    step = logs[kind].event.step
    t = data.frame_times_s[0] * SIM_HZ
    lo, hi = (step, step + 40) if kind == "stalled" else (step - 30, step + 10)
    assert lo <= t <= hi
    assert data.style["event"] == kind and data.style["event_step"] == step


def test_the_default_benchmark_is_unchanged_by_the_long_tail_scenarios():
    default = PRESETS["default"]
    assert set(default.scenario_weights) == set(ROUTINE_WEIGHTS) and default.pool_scenario_weights is None
    assert all(SCENARIOS[n].event is None for n in default.scenario_weights)
    # the long-tail fields are left out of the default hash, as the fields did not exist before
    assert "pool_scenario_weights" not in dataclasses.asdict(default) or default.pool_scenario_weights is None
    train, pool = make_tasks(default)
    assert not any(t.scenario.startswith("lt_") for t in train + pool)


def test_the_long_tail_preset_trains_on_mostly_routine_driving_and_pools_mostly_rare_events():
    train, pool = make_tasks(PRESETS["longtail"])
    share = lambda tasks: np.mean([SCENARIOS[t.scenario].event is not None for t in tasks])  # noqa: E731
    assert 0.05 <= share(train) <= 0.25 and share(pool) >= 0.7


def test_frozen_benchmark_designs_still_hash_as_when_they_were_frozen():
    """A frozen design (the long-tail preset, frozen before any GRPO run on it) keeps its content hash: any change to
    its config, the rare-event code version, the benchmark version or the simulator version fails here."""
    from dial_trl.benchmark.build import FROZEN_DESIGNS, PRESETS

    # the hashes recorded when each design was frozen: longtail with its premise measured, longtail-3split after its
    # build and before any training on it
    assert FROZEN_DESIGNS == {"longtail": "cd1351a48ab0fc5c", "longtail-3split": "d8600322442d40ba"}
    for name, digest in FROZEN_DESIGNS.items():
        assert PRESETS[name].content_hash() == digest, name


def test_an_equivalent_simulator_release_hashes_as_the_one_it_equals(monkeypatch):
    """highway-env 1.12.2 simulates the presets exactly as 1.12.1 (compared table by table) and once gave the same
    frames another content hash; an unrelated release still hashes as itself."""
    import importlib.metadata

    from dial_trl.benchmark.build import PRESETS

    real = importlib.metadata.version

    def release(name: str) -> str:
        return {"highway-env": current[0]}.get(name) or real(name)

    current = ["1.12.1"]
    monkeypatch.setattr(importlib.metadata, "version", release)
    digests = {}
    for v in ("1.12.1", "1.12.2", "1.13.0"):
        current[0] = v
        digests[v] = (PRESETS["default"].content_hash(), PRESETS["longtail"].content_hash())
    assert digests["1.12.1"] == digests["1.12.2"] == ("87bca1b1ce124f37", "cd1351a48ab0fc5c")
    assert digests["1.13.0"][0] != digests["1.12.1"][0] and digests["1.13.0"][1] != digests["1.12.1"][1]
