"""The bird's-eye-view raster (dial_trl/benchmark/bev.py): the ego frame and the pixel grid by hand, and a
rendered scene with a lane and a car ahead where the grid says they are."""

from types import SimpleNamespace

import numpy as np

from dial_trl.benchmark.bev import BEV_RESOLUTION_M, BEV_SIZE, EGO_COL, EGO_ROW, ego_to_pixels, render_bev, to_ego


def test_world_points_in_the_ego_frame_by_hand():
    """Ego at (3, 4) heading +y (π/2): forward is world +y and left is world −x."""
    origin = np.array([3.0, 4.0])
    out = to_ego(np.array([[3.0, 14.0], [1.0, 4.0], [3.0, 4.0]]), origin, np.pi / 2)
    assert np.allclose(out, [[10.0, 0.0], [0.0, 2.0], [0.0, 0.0]], atol=1e-12)


def test_pixels_by_hand():
    """Forward is up the raster (rows decrease), left is left (columns decrease), 1.25 m per pixel."""
    px = ego_to_pixels(np.array([[0.0, 0.0], [12.5, 0.0], [0.0, 2.5]]))
    assert BEV_RESOLUTION_M == 1.25
    assert px.tolist() == [[EGO_COL, EGO_ROW], [EGO_COL, EGO_ROW - 10], [EGO_COL - 2, EGO_ROW]]


def test_a_lane_and_a_car_ahead_land_where_the_grid_says():
    x = np.linspace(-100.0, 100.0, 201)
    lane = SimpleNamespace(xy=np.stack([x, np.zeros_like(x)], 1), heading=np.zeros_like(x), width=np.full_like(x, 4.0))
    road = SimpleNamespace(lanes={("a", "b", 0): lane})
    img = render_bev(
        road,
        np.zeros(2),
        0.0,
        (5.0, 2.0),
        others_xy=np.array([[12.5, 0.0], [np.nan, np.nan]]),
        others_heading=np.zeros(2),
        others_size=np.array([[5.0, 2.0], [5.0, 2.0]]),
    )
    assert img.shape == (BEV_SIZE, BEV_SIZE, 3) and img.dtype == np.uint8
    drivable, centre, agents = (img[..., c] for c in range(3))
    assert drivable[EGO_ROW, EGO_COL] == 255 and drivable[EGO_ROW, EGO_COL - 4] == 0  # 5 m left: off the 4 m lane
    assert centre[EGO_ROW - 20, EGO_COL] == 255 and centre[EGO_ROW - 20, EGO_COL - 3] == 0
    assert agents[EGO_ROW, EGO_COL] == 153  # the ego's box
    assert agents[EGO_ROW - 10, EGO_COL] == 255  # the car 12.5 m ahead
    assert agents[EGO_ROW - 30, EGO_COL] == 0  # nothing further up (the NaN row is an absent car)


def test_a_car_beyond_the_view_radius_is_not_drawn():
    """100 m ahead is past VIEW_RADIUS_M (95 m): off the raster, and not drawn."""
    lane = SimpleNamespace(xy=np.zeros((2, 2)), heading=np.zeros(2), width=np.full(2, 4.0))
    img = render_bev(
        SimpleNamespace(lanes={"l": lane}),
        np.zeros(2),
        0.0,
        (5.0, 2.0),
        others_xy=np.array([[100.0, 0.0]]),
        others_heading=np.zeros(1),
        others_size=np.array([[5.0, 2.0]]),
    )
    assert (img[..., 2] == 255).sum() == 0
