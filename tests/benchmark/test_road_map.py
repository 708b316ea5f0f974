"""The lane samples of a road network (dial_trl/benchmark/road_map.py) on highway-env's straight three-lane road:
lanes 4 m wide with centres at world y = 0, −4, −8 (highway-env's y points down; the log's world frame flips it),
projections, the nearest lane, the distance past the edges and the lane graph, each by hand."""

import numpy as np
import pytest

from dial_trl.benchmark.road_map import SAMPLE_M, RoadMap


@pytest.fixture(scope="module")
def road_map():
    from highway_env.road.road import Road, RoadNetwork

    return RoadMap(Road(network=RoadNetwork.straight_road_network(lanes=3, length=300)))


def test_lanes_are_sampled_every_metre_in_the_world_frame(road_map):
    lanes = sorted(road_map.lanes)
    assert lanes == [("0", "1", 0), ("0", "1", 1), ("0", "1", 2)]
    lane = road_map.lanes[("0", "1", 1)]
    assert np.allclose(lane.xy[:3], [[0.0, -4.0], [1.0, -4.0], [2.0, -4.0]]) and np.diff(lane.s)[0] == SAMPLE_M
    assert np.allclose(lane.heading, 0.0) and np.allclose(lane.width, 4.0)


def test_projection_nearest_lane_and_distance_past_the_edges(road_map):
    s, lateral = road_map.project(("0", "1", 1), np.array([100.3, -3.0]))
    assert s == pytest.approx(100.3) and lateral == pytest.approx(1.0)  # 1 m left of the centreline
    assert road_map.closest_lane(np.array([50.0, -7.5]), 0.0) == ("0", "1", 2)
    assert road_map.closest_lane(np.array([50.0, -7.5]), np.pi) == ("0", "1", 2)  # no lane heads back: the best anyway
    far = road_map.off_road_distance(np.array([[100.0, 1.5], [100.0, 4.0], [100.0, -13.0]]))
    assert far == pytest.approx([0.0, 2.0, 3.0])  # inside lane 0; 2 m past its edge at y = 2; 3 m below −10


def test_the_lane_graph(road_map):
    assert sorted(road_map.side_lanes(("0", "1", 1))) == [("0", "1", 0), ("0", "1", 2)]
    assert road_map.successors(("0", "1", 1)) == []  # the road ends at node "1"
