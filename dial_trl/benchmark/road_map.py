"""Sampled lane geometry of a highway-env road network, in the log's right-handed world frame.

Every lane is sampled along its centreline every :data:`SAMPLE_M` metres (position, heading, width). The samples
serve the BEV raster, the off-road test of rater candidates, and lane-following candidate paths.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dial_trl.benchmark.simulate import to_world

SAMPLE_M = 1.0
MAX_LANE_M = 2000.0  # highway-env's straight highways are 10 km long; nothing past 2 km is ever in view


@dataclass
class LaneSamples:
    index: tuple
    s: np.ndarray  # [P] arc length along the lane (m)
    xy: np.ndarray  # [P, 2] centreline (world)
    heading: np.ndarray  # [P] (world)
    width: np.ndarray  # [P]


class RoadMap:
    """Lane samples of one road network, plus its lane graph (``successors``, ``side_lanes``)."""

    def __init__(self, road: object):
        self.network = road.network  # type: ignore[attr-defined]
        self.lanes: dict[tuple, LaneSamples] = {}
        for _from, to_dict in self.network.graph.items():
            for _to, lanes in to_dict.items():
                for i, lane in enumerate(lanes):
                    length = min(float(lane.length), MAX_LANE_M)
                    s = np.arange(0.0, length + 1e-6, SAMPLE_M)
                    if s[-1] < length:
                        s = np.append(s, length)
                    xy = np.stack([lane.position(float(si), 0.0) for si in s])
                    hd = np.array([lane.heading_at(float(si)) for si in s])
                    wd = np.array([lane.width_at(float(si)) for si in s])
                    self.lanes[(_from, _to, i)] = LaneSamples((_from, _to, i), s, to_world(xy), -hd, wd)
        self.all_xy = np.concatenate([ln.xy for ln in self.lanes.values()])
        self.all_half_width = np.concatenate([ln.width / 2 for ln in self.lanes.values()])

    def successors(self, index: tuple) -> list[tuple]:
        """Lanes that continue ``index`` at its end (same lane id when the next road has as many lanes)."""
        _from, _to, _id = index
        out = []
        for nxt, lanes in self.network.graph.get(_to, {}).items():
            n_here = len(self.network.graph[_from][_to])
            if len(lanes) == n_here:
                out.append((_to, nxt, _id))
            else:
                end = self.lanes[index].xy[-1]
                dists = [np.linalg.norm(self.lanes[(_to, nxt, j)].xy[0] - end) for j in range(len(lanes))]
                out.append((_to, nxt, int(np.argmin(dists))))
        return out

    def side_lanes(self, index: tuple) -> list[tuple]:
        return list(self.network.side_lanes(index))

    def project(self, index: tuple, xy: np.ndarray) -> tuple[float, float]:
        """(s, signed lateral offset, + left) of a world point on lane ``index`` (nearest sample)."""
        ln = self.lanes[index]
        k = int(np.argmin(np.sum((ln.xy - xy) ** 2, axis=1)))
        d = xy - ln.xy[k]
        h = ln.heading[k]
        return float(ln.s[k] + d[0] * np.cos(h) + d[1] * np.sin(h)), float(-d[0] * np.sin(h) + d[1] * np.cos(h))

    def closest_lane(self, xy: np.ndarray, heading: float) -> tuple:
        """Lane whose centreline is nearest to ``xy`` among those heading within 60° of ``heading``."""
        best, best_d = None, np.inf
        for idx, ln in self.lanes.items():
            d2 = np.sum((ln.xy - xy) ** 2, axis=1)
            k = int(np.argmin(d2))
            dh = np.abs(np.angle(np.exp(1j * (ln.heading[k] - heading))))
            score = np.sqrt(d2[k]) + (0.0 if dh < np.radians(60) else 1e3)
            if score < best_d:
                best, best_d = idx, score
        return best

    def off_road_distance(self, points: np.ndarray) -> np.ndarray:
        """Distance (m) of each point [..., 2] beyond the nearest lane's edge (0 on a lane)."""
        flat = points.reshape(-1, 2)
        near = np.abs(self.all_xy[None, :, 0] - flat[:, None, 0]) < 30.0
        out = np.empty(flat.shape[0])
        for i in range(flat.shape[0]):
            cand = near[i]
            if not cand.any():
                out[i] = 30.0
                continue
            d = np.linalg.norm(self.all_xy[cand] - flat[i], axis=1) - self.all_half_width[cand]
            out[i] = max(float(d.min()), 0.0)
        return out.reshape(points.shape[:-1])
