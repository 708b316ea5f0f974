"""Closed-loop driving metrics of one episode and their aggregate over episodes.

Per episode, over the steps after the hand-over (the first plan) until the episode ends (its duration, or the
first collision, which ends it):

- ``collision``: the ego's box overlapped another vehicle's (highway-env's collision test);
  ``time_to_collision_s``: seconds from the hand-over to it (episodes with a collision only);
- ``off_road``: the ego's centre was ever more than 0.5 m past every lane's edge (the rater rule's tolerance);
- ``progress_m``: metres along the route (:class:`~dial_trl.reproduce.closed_loop.navigation.ReferenceRoute`);
  ``route_completion`` = progress / the demonstrator's progress over the whole evaluated window, clipped to [0, 1];
- ``min_ttc_s``: the smallest time-to-collision under constant velocities with any vehicle ahead in the ego's
  corridor (lateral overlap of the boxes, widened by 0.5 m): gap / closing speed, capped at 10 s (0 at a
  collision);
- ``mean_abs_jerk``, ``mean_abs_lat_acc``: from the ego's speed and heading resampled at 4 Hz, like the plans:
  a = Δv / Δt, jerk = Δa / Δt, lateral acceleration = v · Δψ / Δt;
- ``plan_rfs``: the mean standard WOD-E2E RFS of the plans made in the loop, scored against three rater
  trajectories built by the benchmark's rater rule on the visited states (the executed future plays the logged
  one), for plans with 5 s of recorded future.

The aggregate (:func:`aggregate`) gives the mean and the standard error of the mean over episodes (sample standard
deviation / √n; for rates the same formula on 0/1 values) per scenario and overall.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence

import numpy as np

from dial_trl.benchmark.bev import to_ego
from dial_trl.benchmark.raters import OFF_ROAD_TOLERANCE_M
from dial_trl.benchmark.road_map import RoadMap
from dial_trl.benchmark.simulate import SIM_HZ, EpisodeLog

TTC_CAP_S = 10.0
CORRIDOR_MARGIN_M = 0.5
KINEMATICS_HZ = 4
#: Metrics that are averaged over episodes; rates are the means of 0/1 values.
EPISODE_METRICS = (
    "collision",
    "off_road",
    "progress_m",
    "route_completion",
    "min_ttc_s",
    "mean_abs_jerk",
    "mean_abs_lat_acc",
    "plan_rfs",
)
#: Averaged only over the episodes where it is defined (not NaN).
CONDITIONAL_METRICS = ("time_to_collision_s",)


def min_time_to_collision(log: EpisodeLog, start: int, end: int) -> float:
    """Smallest constant-velocity TTC with a vehicle ahead in the ego's corridor over steps start … end."""
    best = TTC_CAP_S
    ego_l, ego_w = log.ego_size
    for i in range(max(start, 1), end + 1):
        xy, heading = log.ego[i, :2], float(log.ego[i, 2])
        rel = to_ego(log.others_xy[i], xy, heading)  # [M, 2]
        vel_o = (log.others_xy[i] - log.others_xy[i - 1]) * SIM_HZ
        c, s = np.cos(heading), np.sin(heading)
        vo_x = vel_o[:, 0] * c + vel_o[:, 1] * s
        ve_x = log.ego[i, 4] * c + log.ego[i, 5] * s
        lat = np.abs(rel[:, 1]) - (ego_w + log.others_size[:, 1]) / 2
        gap = rel[:, 0] - (ego_l + log.others_size[:, 0]) / 2
        closing = ve_x - vo_x
        ok = np.isfinite(gap) & np.isfinite(closing) & (rel[:, 0] > 0) & (lat < CORRIDOR_MARGIN_M) & (closing > 1e-3)
        if ok.any():
            best = min(best, float(np.min(np.maximum(gap[ok], 0.0) / closing[ok])))
    return best


def kinematics(log: EpisodeLog, start: int, end: int) -> tuple[float, float]:
    """(mean |jerk| m/s³, mean |lateral acceleration| m/s²) at 4 Hz over steps start … end (NaN if too short)."""
    idx = np.arange(start, end + 1, SIM_HZ // KINEMATICS_HZ)
    if len(idx) < 4:
        return math.nan, math.nan
    dt = 1.0 / KINEMATICS_HZ
    v = log.ego[idx, 3]
    psi = np.unwrap(log.ego[idx, 2])
    acc = np.diff(v) / dt
    jerk = np.diff(acc) / dt
    lat = v[:-1] * np.diff(psi) / dt
    return float(np.mean(np.abs(jerk))), float(np.mean(np.abs(lat)))


def off_road(road_map: RoadMap, log: EpisodeLog, start: int, end: int) -> bool:
    """Whether the ego's centre left the lanes by more than the tolerance at any recorded 0.25 s step."""
    pts = log.ego[start : end + 1 : SIM_HZ // KINEMATICS_HZ, :2]
    return bool((road_map.off_road_distance(pts) > OFF_ROAD_TOLERANCE_M).any())


def aggregate(episodes: Sequence[Mapping[str, float]]) -> dict[str, dict[str, float]]:
    """``{metric: {"mean", "se", "n"}}`` over ``episodes`` (NaN values skipped; se NaN below two values)."""
    out: dict[str, dict[str, float]] = {}
    for name in (*EPISODE_METRICS, *CONDITIONAL_METRICS):
        vals = np.array([float(e[name]) for e in episodes if name in e], dtype=float)
        vals = vals[np.isfinite(vals)]
        n = len(vals)
        mean = float(vals.mean()) if n else math.nan
        se = float(vals.std(ddof=1) / math.sqrt(n)) if n > 1 else math.nan
        out[name] = {"mean": mean, "se": se, "n": n}
    out["episodes"] = {"mean": float(len(episodes)), "se": math.nan, "n": len(episodes)}
    return out


def aggregate_by_scenario(episodes: Iterable[Mapping]) -> dict[str, dict[str, dict[str, float]]]:
    """:func:`aggregate` per scenario, plus ``"overall"``."""
    eps = list(episodes)
    out = {name: aggregate([e for e in eps if e["scenario"] == name]) for name in sorted({e["scenario"] for e in eps})}
    out["overall"] = aggregate(eps)
    return out
