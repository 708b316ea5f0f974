"""The benchmark's "camera": an ego-centred, heading-aligned bird's-eye-view raster.

``observation.images.bev`` is 3 × 64 × 64 (LeRobot stores it as an H × W × 3 uint8 image; it loads as float32 in
[0, 1]). One pixel is 1.25 m; the ego sits at row 52, column 32 and faces up, so the view spans 65 m ahead, 15 m
behind and 40 m to each side. Forward is up (decreasing row), left is left (decreasing column).

Channels:
  0. drivable area: lane surfaces (1.0);
  1. lane centrelines (1.0), so lane structure and count are visible;
  2. agents: other vehicles now (1.0) and 1 s ago (0.4, a motion trail), the ego's own box (0.6).
"""

from __future__ import annotations

import numpy as np
from PIL import Image, ImageDraw

from dial_trl.benchmark.road_map import RoadMap

BEV_SIZE = 64
BEV_RESOLUTION_M = 1.25
EGO_ROW = 52
EGO_COL = 32
VIEW_RADIUS_M = 95.0  # covers the raster's farthest corner


def to_ego(xy: np.ndarray, origin: np.ndarray, heading: float) -> np.ndarray:
    """World points [..., 2] → ego frame at (origin, heading): +x forward, +y left."""
    c, s = np.cos(heading), np.sin(heading)
    d = np.asarray(xy, dtype=float) - origin
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], axis=-1)


def ego_to_pixels(xy_ego: np.ndarray) -> np.ndarray:
    """Ego-frame points [..., 2] → (column, row) pixel coordinates."""
    col = EGO_COL - xy_ego[..., 1] / BEV_RESOLUTION_M
    row = EGO_ROW - xy_ego[..., 0] / BEV_RESOLUTION_M
    return np.stack([col, row], axis=-1)


def _box(center: np.ndarray, heading: float, length: float, width: float) -> np.ndarray:
    c, s = np.cos(heading), np.sin(heading)
    corners = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]]) * np.array([length / 2, width / 2])
    return center + corners @ np.array([[c, s], [-s, c]])


def render_bev(
    road_map: RoadMap,
    ego_xy: np.ndarray,
    ego_heading: float,
    ego_size: tuple[float, float],
    *,
    others_xy: np.ndarray,
    others_heading: np.ndarray,
    others_size: np.ndarray,
    others_xy_past: np.ndarray | None = None,
    others_heading_past: np.ndarray | None = None,
) -> np.ndarray:
    """Rasterise one frame; returns uint8 [64, 64, 3]. Absent vehicles are NaN rows in ``others_*``."""
    layers = [Image.new("L", (BEV_SIZE, BEV_SIZE), 0) for _ in range(3)]
    draws = [ImageDraw.Draw(im) for im in layers]
    for lane in road_map.lanes.values():
        near = np.sum((lane.xy - ego_xy) ** 2, axis=1) < VIEW_RADIUS_M**2
        if not near.any():
            continue
        idx = np.nonzero(near)[0]
        sl = slice(max(idx[0] - 1, 0), idx[-1] + 2)
        xy, hd, half = lane.xy[sl], lane.heading[sl], lane.width[sl] / 2
        normal = np.stack([-np.sin(hd), np.cos(hd)], axis=-1)
        left, right = xy + normal * half[:, None], xy - normal * half[:, None]
        poly = ego_to_pixels(to_ego(np.concatenate([left, right[::-1]]), ego_xy, ego_heading))
        draws[0].polygon([tuple(p) for p in poly], fill=255)
        line = ego_to_pixels(to_ego(xy, ego_xy, ego_heading))
        if len(line) > 1:
            draws[1].line([tuple(p) for p in line], fill=255, width=1)

    def draw_agents(xys: np.ndarray, headings: np.ndarray, value: int) -> None:
        for j in range(xys.shape[0]):
            if not np.isfinite(xys[j]).all() or np.sum((xys[j] - ego_xy) ** 2) > VIEW_RADIUS_M**2:
                continue
            box = _box(to_ego(xys[j], ego_xy, ego_heading), headings[j] - ego_heading, *others_size[j])
            draws[2].polygon([tuple(p) for p in ego_to_pixels(box)], fill=value)

    if others_xy_past is not None and others_heading_past is not None:
        draw_agents(others_xy_past, others_heading_past, 102)
    draw_agents(others_xy, others_heading, 255)
    ego_box = _box(np.zeros(2), 0.0, *ego_size)
    draws[2].polygon([tuple(p) for p in ego_to_pixels(ego_box)], fill=153)
    return np.stack([np.asarray(im) for im in layers], axis=-1)
