"""Frame plots (dial_trl/viz.py): the raster's colours per layer, trajectories on the raster's own pixel grid, and
a drawn frame whose lines sit where the grid puts the waypoints."""

import numpy as np

from dial_trl.benchmark.bev import EGO_COL, EGO_ROW
from dial_trl.viz import bev_to_rgb, ego_to_image, plot_frame


def test_each_layer_gets_its_colour():
    bev = np.zeros((3, 4, 4), dtype=np.uint8)  # channels first, uint8, as the datasets store it
    bev[0, 0, 0] = 255  # road
    bev[1, 0, 1] = 255  # centre line
    bev[2, 0, 2] = 255  # another vehicle
    bev[2, 0, 3] = 153  # the ego
    bev[2, 1, 0] = 102  # a vehicle's past position
    rgb = bev_to_rgb(bev)
    assert rgb.shape == (4, 4, 3)
    assert np.allclose(rgb[0, 0], (0.55, 0.55, 0.58)) and np.allclose(rgb[0, 1], (0.8, 0.8, 0.8))
    assert np.allclose(rgb[0, 2], (0.12, 0.35, 0.85)) and np.allclose(rgb[0, 3], (0.0, 0.0, 0.0))
    assert np.allclose(rgb[1, 0], (0.6, 0.72, 0.95)) and np.allclose(rgb[3, 3], 0.97)  # background
    assert np.allclose(bev_to_rgb(bev.transpose(1, 2, 0) / 255.0), rgb)  # channels last, floats in [0, 1]


def test_trajectories_land_on_the_raster_grid():
    cols, rows = ego_to_image(np.array([[0.0, 0.0], [12.5, -2.5]]))
    assert cols.tolist() == [EGO_COL, EGO_COL + 2] and rows.tolist() == [EGO_ROW, EGO_ROW - 10]


def test_a_drawn_frame_has_its_lines_where_the_waypoints_are(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    logged = np.stack([np.arange(1, 21) * 1.25, np.zeros(20)], 1)  # straight ahead, one pixel per waypoint
    raters = np.stack([logged, logged + [0.0, 2.5], logged - [0.0, 2.5]])
    fig, ax = plt.subplots()
    plot_frame(ax, np.zeros((3, 64, 64), np.uint8), logged, raters, rater_scores=[9.0, 6.0, 4.0], title="t")
    lines = {line.get_label(): line for line in ax.get_lines()}
    assert set(lines) == {"rater 1 9.0", "rater 2 6.0", "rater 3 4.0", "logged"}
    assert lines["logged"].get_xdata().tolist() == [EGO_COL] * 20
    assert lines["logged"].get_ydata().tolist() == [EGO_ROW - k for k in range(1, 21)]
    assert lines["rater 2 6.0"].get_xdata().tolist() == [EGO_COL - 2] * 20  # 2.5 m to the left
    fig.savefig(tmp_path / "frame.png")
    plt.close(fig)
    assert (tmp_path / "frame.png").stat().st_size > 0
