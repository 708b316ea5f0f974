"""Rule-based stand-in for WOD-E2E's human raters: candidate futures, their scores, and the three shown.

WOD-E2E raters draw up to three trajectories per labelled frame and score each 0–10. We cannot ask people, so a
documented rule plays the rater:

1. **Candidates.** Paths along the road network's lanes from the ego's position — keep the current lane, change
   to each side lane, and every branch the lane graph offers at junctions (turns, exits) — crossed with speed
   profiles (constant speed, ±1 and +2 m/s², −1.5 and −3.5 m/s², clamped at standstill). A smooth quintic blend
   carries the ego from its current lateral offset onto the path (1.5 s within the lane, 3.5 s for a lane change).
   The logged future is one more candidate, scored by the same rule and never favoured.
2. **Score** = 10 − penalties, clipped to [0, 10], against the other agents' *logged* futures and the map:
   collision (front or side overlap of the two boxes at a waypoint: −8), near miss (time gap to a vehicle ahead
   under 1 s: −1, under 0.5 s: −2; side clearance under 1 m while alongside: −2), off-road (more than 0.5 m past
   a lane edge: −3 − 1/m, at most −6), route compliance (taking a branch the logged route does not take, before
   5 s: −5), progress (travelled distance under 80% of the best safe, compliant candidate's: up to −4), speeding
   (over 1.15 × the scenario's speed limit: up to −3), comfort (|acceleration| over 3.5 m/s²: −1, over 5: −2).
3. **Selection.** Near-duplicates (mean distance < 1 m) are merged. Rater 1 is the best candidate; rater 2 the best
   whose intent differs from rater 1's (else the best at least 3 m away at 5 s); rater 3 is drawn uniformly among
   the remaining distinct candidates, preferring a third intent, so poor behaviours are shown too.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from dial_trl.benchmark.bev import to_ego
from dial_trl.benchmark.frames import FUTURE_SPAN, STEP, future_world
from dial_trl.benchmark.road_map import RoadMap
from dial_trl.benchmark.simulate import EpisodeLog
from dial_trl.intents import label_intents

HORIZON_T = np.arange(1, 21) * 0.25  # waypoint times (s)
ACCEL_PROFILES = (0.0, 1.0, 2.0, -1.5, -3.5)  # m/s²
BLEND_LANE_S = 1.5
BLEND_LANE_CHANGE_S = 3.5
MAX_PATHS = 8

COLLISION_PENALTY = 8.0
ROUTE_PENALTY = 5.0
OFF_ROAD_TOLERANCE_M = 0.5
PROGRESS_FRACTION = 0.8
SPEEDING_FACTOR = 1.15


@dataclass
class Candidate:
    name: str
    world: np.ndarray  # [20, 2]
    roads: tuple  # road (from, to) sequence of its path, for route compliance
    score: float = 0.0
    intent: int = 0
    penalties: dict | None = None


def _quintic(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return 10 * x**3 - 15 * x**4 + 6 * x**5


def _paths(road_map: RoadMap, start: tuple, s0: float, length: float) -> list[tuple[np.ndarray, tuple]]:
    """Lane-graph paths from (start, s0) at least ``length`` long: (polyline [P, 2], road sequence)."""
    out: list[tuple[np.ndarray, tuple]] = []

    def walk(index: tuple, pts: list[np.ndarray], roads: tuple, got: float) -> None:
        if len(out) >= MAX_PATHS:
            return
        lane = road_map.lanes[index]
        seg = lane.xy[lane.s >= s0] if not pts else lane.xy
        pts = pts + [seg]
        got += lane.s[-1] - (s0 if len(pts) == 1 else 0.0)
        roads = roads + (index[:2],)
        nxt = road_map.successors(index)
        if got >= length or not nxt or len(roads) > 6:
            out.append((np.concatenate(pts), roads))
            return
        for n in nxt:
            if n[:2] not in roads:
                walk(n, pts, roads, got)

    walk(start, [], (), 0.0)
    return out


def _along(poly: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Points at arc lengths ``dist`` along a polyline, extended straight past its end."""
    seg = np.diff(poly, axis=0)
    seg_len = np.linalg.norm(seg, axis=1)
    keep = seg_len > 1e-6
    poly = np.concatenate([poly[:1], poly[1:][keep]])
    cum = np.concatenate([[0.0], np.cumsum(seg_len[keep])])
    if len(poly) < 2:
        return np.repeat(poly[:1], len(dist), axis=0)
    x = np.interp(dist, cum, poly[:, 0])
    y = np.interp(dist, cum, poly[:, 1])
    over = dist > cum[-1]
    if over.any():
        d = (poly[-1] - poly[-2]) / np.linalg.norm(poly[-1] - poly[-2])
        extra = (dist[over] - cum[-1])[:, None] * d
        x[over], y[over] = (poly[-1] + extra).T
    return np.stack([x, y], axis=1)


def _distance_profile(v0: float, accel: float, v_max: float) -> np.ndarray:
    v, s, out, dt = v0, 0.0, [], 0.05
    for k in range(1, 101):
        v = float(np.clip(v + accel * dt, 0.0, max(v_max, v0)))
        s += v * dt
        if k % 5 == 0:
            out.append(s)
    return np.array(out)


def build_candidates(log: EpisodeLog, road_map: RoadMap, i0: int, speed_limit: float) -> list[Candidate]:
    """Lane-following candidates × speed profiles, plus the logged future (world frame)."""
    xy, heading = log.ego[i0, :2], float(log.ego[i0, 2])
    v0 = float(np.hypot(*log.ego[i0, 4:6]))
    lane = road_map.closest_lane(xy, heading)
    starts = [(lane, BLEND_LANE_S)] + [(side, BLEND_LANE_CHANGE_S) for side in road_map.side_lanes(lane)]
    reach = v0 * 5 + 0.5 * 2.0 * 25 + 20.0
    cands = []
    for start, blend in starts:
        s0, _ = road_map.project(start, xy)
        for poly, roads in _paths(road_map, start, max(s0, 0.0), reach):
            offset = xy - _along(poly, np.array([0.0]))[0]
            w = _quintic(HORIZON_T / blend)[:, None]
            for a in ACCEL_PROFILES:
                pts = _along(poly, _distance_profile(v0, a, 1.3 * speed_limit)) + (1 - w) * offset
                cands.append(Candidate(f"{'->'.join(r[1] for r in roads)}|lane{start[2]}|a{a:+.1f}", pts, roads))
    logged = future_world(log, i0)
    cands.append(Candidate("logged", logged, _roads_of(road_map, logged, heading)))
    return cands


def _roads_of(road_map: RoadMap, pts: np.ndarray, heading: float) -> tuple:
    roads: list[tuple] = []
    prev = np.array([0.0, 0.0])
    for k, p in enumerate(pts):
        h = heading if k == 0 else float(np.arctan2(*(p - prev)[::-1]))
        r = road_map.closest_lane(p, h)[:2]
        if not roads or roads[-1] != r:
            roads.append(r)
        prev = p
    return tuple(roads)


def _logged_roads(log: EpisodeLog, road_map: RoadMap, i0: int) -> tuple:
    pts = log.ego[i0 :: STEP * 2, :2]
    return _roads_of(road_map, pts, float(log.ego[i0, 2]))


def route_roads(road_map: RoadMap, track: np.ndarray, start: int) -> set:
    """Roads (from, to) a 20 Hz ego track [N, >=3] visits from step ``start`` on, sampled every 0.5 s: the route
    that the route-compliance rule holds candidates to."""
    return set(_roads_of(road_map, track[start :: STEP * 2, :2], float(track[start, 2])))


def score_candidates(
    cands: list[Candidate],
    log: EpisodeLog,
    road_map: RoadMap,
    i0: int,
    speed_limit: float,
    *,
    route: set | None = None,
) -> None:
    """Fill ``score``, ``intent`` and ``penalties`` of every candidate in place (rules in the module doc).

    ``route``: the roads the route takes (:func:`route_roads`); default: those of the logged future."""
    fut = np.arange(i0 + STEP, i0 + FUTURE_SPAN + 1, STEP)
    others = log.others_xy[fut]  # [20, M, 2]
    lengths, widths = log.others_size[:, 0], log.others_size[:, 1]
    ego_l, ego_w = log.ego_size
    logged_roads = set(_logged_roads(log, road_map, i0)) if route is None else route
    origin, heading = log.ego[i0, :2], float(log.ego[i0, 2])
    v0 = float(np.hypot(*log.ego[i0, 4:6]))
    ego_pts = np.stack([to_ego(c.world, origin, heading) for c in cands])
    intents = label_intents(torch.as_tensor(ego_pts, dtype=torch.float32), torch.full((len(cands),), v0)).tolist()
    progress = []
    for c, intent in zip(cands, intents, strict=True):
        pen: dict[str, float] = {}
        pts = c.world
        prev = np.concatenate([log.ego[i0 : i0 + 1, :2], pts[:-1]])
        d = pts - prev
        hd = np.arctan2(d[:, 1], d[:, 0])
        hd = np.where(np.linalg.norm(d, axis=1) < 0.05, heading, hd)
        rel = others - pts[:, None]  # [20, M, 2]
        dx = rel[..., 0] * np.cos(hd)[:, None] + rel[..., 1] * np.sin(hd)[:, None]
        dy = -rel[..., 0] * np.sin(hd)[:, None] + rel[..., 1] * np.cos(hd)[:, None]
        valid = np.isfinite(dx)
        dxv, dyv = np.where(valid, dx, 1e6), np.where(valid, dy, 1e6)
        long_clear = np.abs(dxv) - (ego_l + lengths) / 2
        lat_clear = np.abs(dyv) - (ego_w + widths) / 2
        if ((long_clear < 0) & (lat_clear < 0.2) & (dxv > -1.0)).any():
            pen["collision"] = COLLISION_PENALTY
        speed = np.linalg.norm(d, axis=1) / 0.25
        ahead = (dxv > 0) & (lat_clear < 0.3)
        gap_t = np.where(ahead, long_clear / np.maximum(speed[:, None], 1.0), np.inf).min()
        if gap_t < 0.5:
            pen["near_miss"] = 2.0
        elif gap_t < 1.0:
            pen["near_miss"] = 1.0
        if ((long_clear < 0) & (lat_clear >= 0.2) & (lat_clear < 1.0)).any():
            pen["near_miss"] = max(pen.get("near_miss", 0.0), 2.0)
        off = float(road_map.off_road_distance(pts).max())
        if off > OFF_ROAD_TOLERANCE_M:
            pen["off_road"] = min(3.0 + off, 6.0)
        diverged = [r for r in c.roads if r not in logged_roads]
        if diverged and c.name != "logged":
            pen["route"] = ROUTE_PENALTY
        v_end = speed[-2:].mean()
        if v_end > SPEEDING_FACTOR * speed_limit:
            pen["speeding"] = min(3.0, 1.5 * (v_end / speed_limit - SPEEDING_FACTOR) / 0.1)
        acc = np.abs(np.diff(speed)) / 0.25
        if acc.max() > 5.0:
            pen["comfort"] = 2.0
        elif acc.max() > 3.5:
            pen["comfort"] = 1.0
        c.penalties, c.intent = pen, int(intent)
        travelled = float(
            np.linalg.norm(np.diff(np.concatenate([log.ego[i0 : i0 + 1, :2], pts]), axis=0), axis=1).sum()
        )
        progress.append(travelled)
    unsafe = {"collision", "route", "off_road"}
    safe = [p for c, p in zip(cands, progress, strict=True) if not unsafe & set(c.penalties)]
    best = max(safe) if safe else max(progress)
    for c, p in zip(cands, progress, strict=True):
        if best > 1.0 and p < PROGRESS_FRACTION * best:
            c.penalties["progress"] = 4.0 * min((PROGRESS_FRACTION * best - p) / (PROGRESS_FRACTION * best), 1.0)
        c.score = float(np.clip(round(10.0 - sum(c.penalties.values()), 1), 0.0, 10.0))


def select_raters(cands: list[Candidate], rng: np.random.Generator) -> list[Candidate]:
    """Three distinct candidates: the best, the best of another intent, and a random third (see module doc)."""
    order = sorted(range(len(cands)), key=lambda i: (-cands[i].score, cands[i].name))
    distinct: list[Candidate] = []
    for i in order:
        if all(np.linalg.norm(cands[i].world - d.world, axis=1).mean() >= 1.0 for d in distinct):
            distinct.append(cands[i])
    first = distinct[0]
    rest = distinct[1:]
    other = [c for c in rest if c.intent != first.intent]
    far = [c for c in rest if np.linalg.norm(c.world[-1] - first.world[-1]) >= 3.0]
    second = (other or far or rest or [first])[0]
    remaining = [c for c in rest if c is not second]
    third_pool = [c for c in remaining if c.intent not in (first.intent, second.intent)] or remaining
    third = third_pool[int(rng.integers(len(third_pool)))] if third_pool else second
    return [first, second, third]
