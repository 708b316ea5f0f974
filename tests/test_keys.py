"""The key schema (dial_trl/keys.py): its documented tables name the module's constants, the documented shapes are
the shape constants and DIAL §3's 20 waypoints over 5 s, and a built dataset carries the frame keys in those
shapes."""

import re

import pytest

from dial_trl import keys

#: key -> documented shape, read from the module's tables (``[*, 16, 6] float32``).
DOCUMENTED = {
    m["key"]: m["shape"] for m in re.finditer(r"^``(?P<key>[a-z_.]+)``\s+\[(?P<shape>[^\]]*)\]", keys.__doc__, re.M)
}
CONSTANTS = {name: value for name, value in vars(keys).items() if name.isupper() and isinstance(value, str)}


def test_every_documented_key_is_a_constant_and_no_two_constants_share_a_name():
    assert len(DOCUMENTED) >= 20
    assert sorted(set(DOCUMENTED) - set(CONSTANTS.values())) == []
    values = list(CONSTANTS.values())
    assert len(values) == len(set(values)), sorted(v for v in values if values.count(v) > 1)


def test_the_documented_shapes_are_the_shape_constants():
    assert DOCUMENTED[keys.STATE] == f"*, {keys.PAST_STEPS}, {keys.STATE_DIM}" == "*, 16, 6"
    assert DOCUMENTED[keys.ACTION] == f"*, {keys.FUTURE_STEPS}, {keys.WAYPOINT_DIM}" == "*, 20, 2"
    assert DOCUMENTED[keys.RATER_TRAJECTORIES] == f"*, {keys.NUM_RATERS}, {keys.FUTURE_STEPS}, {keys.WAYPOINT_DIM}"
    assert keys.FUTURE_STEPS / keys.WAYPOINT_HZ == 5.0  # DIAL §3: a 5 s future at 4 Hz
    assert keys.PAST_STEPS / keys.WAYPOINT_HZ == 4.0  # WOD-E2E: 16 past states, -3.75 ... 0 s


@pytest.mark.parametrize("split", ["train", "pool"])
def test_a_built_dataset_carries_the_frame_keys_in_their_documented_shapes(smoke_benchmark, split):
    from dial_trl.data import load_benchmark

    bench = load_benchmark(smoke_benchmark)
    frames = (bench.train if split == "train" else bench.pool).frames
    frame_keys = [keys.STATE, keys.INIT_SPEED, keys.ROUTE, keys.ACTION, keys.INTENT]
    if split == "pool":
        frame_keys += [keys.RATER_TRAJECTORIES, keys.RATER_SCORES, keys.RATER_MASK]
    for key in frame_keys:
        shape = [int(d) for d in DOCUMENTED[key].split(", ")[1:]]
        assert list(frames[key].shape[1:]) == shape, key
