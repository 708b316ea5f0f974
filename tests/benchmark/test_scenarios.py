"""The scenario table (dial_trl/benchmark/scenarios.py): every scenario names a highway-env environment that
exists, the default mix is the routine scenarios only, and the demonstrator's style ranges are ordered."""

import gymnasium as gym
import highway_env  # noqa: F401 - registers the environments

from dial_trl.benchmark.scenarios import ROUTINE_WEIGHTS, SCENARIOS, SPEED_REDRAW_MEAN_S, STYLE_RANGES


def test_every_scenario_names_a_registered_environment_and_a_sane_episode():
    for name, s in SCENARIOS.items():
        assert s.name == name and s.env_id in gym.registry, s.env_id
        assert s.duration_s >= 10.0  # 4 s of past and 5 s of future need at least 9 s
        lo, hi = s.speed_range
        assert 0 < lo < hi, name
        assert s.id_prefix and len({x.id_prefix for x in SCENARIOS.values()}) == len(SCENARIOS)


def test_the_default_mix_is_the_routine_scenarios_and_rare_events_are_never_in_it():
    events = {n for n, s in SCENARIOS.items() if s.event is not None}
    assert events and not events & set(ROUTINE_WEIGHTS)
    assert all(SCENARIOS[n].weight == 0.0 for n in events)
    assert set(ROUTINE_WEIGHTS) == {"highway", "merge", "two_way", "intersection", "roundabout", "u_turn"}
    assert all(w > 0 for w in ROUTINE_WEIGHTS.values())


def test_style_ranges_are_ordered_and_the_redraw_is_slower_than_a_frame():
    assert all(lo < hi for lo, hi in STYLE_RANGES.values())
    assert STYLE_RANGES["COMFORT_ACC_MIN"][1] < 0 < STYLE_RANGES["COMFORT_ACC_MAX"][0]
    assert SPEED_REDRAW_MEAN_S > 0.5  # frames are cut every 0.5 s
