"""Cut WOD-E2E-shaped frames out of a recorded episode (schema in :mod:`dial_trl.keys`).

A frame at step i0 (time t0) is expressed in the ego frame at t0 (+x forward, +y left): 16 past states at 4 Hz
(−3.75 … 0 s: x, y, vx, vy, ax, ay), the 20 future positions at 0.25 … 5 s, the speed at t0, a routing command,
the BEV raster and the rule-derived intent of the future.
"""

from __future__ import annotations

import numpy as np
import torch

from dial_trl import keys
from dial_trl.benchmark.bev import render_bev, to_ego
from dial_trl.benchmark.road_map import RoadMap
from dial_trl.benchmark.simulate import SIM_HZ, EpisodeLog
from dial_trl.intents import Route, label_intents

STEP = SIM_HZ // 4  # sim steps per 0.25 s waypoint
PAST_SPAN = STEP * (keys.PAST_STEPS - 1)  # 3.75 s
FUTURE_SPAN = STEP * keys.FUTURE_STEPS  # 5 s
ROUTE_LOOKAHEAD_S = 8.0  # the routing command looks past the 5 s horizon, as a navigator would
ROUTE_TURN_RAD = np.radians(45.0)  # a net heading change beyond this ahead means the route turns
TRAIL_S = 1.0  # BEV motion trail of other agents


def frame_steps(log: EpisodeLog, every_s: float = 0.5, min_past_s: float = 4.0) -> list[int]:
    """Steps at which a full frame (>= ``min_past_s`` of past, 5 s of future) can be cut, every ``every_s``."""
    first = int(round(min_past_s * SIM_HZ))
    last = log.num_steps - 1 - FUTURE_SPAN
    stride = int(round(every_s * SIM_HZ))
    return list(range(first, last + 1, stride))


def route_command_from_headings(headings: np.ndarray) -> int:
    """The routing command for a route whose headings (world, rad) from here to 8 s ahead are ``headings``:
    GO_LEFT / GO_RIGHT when the net heading change exceeds ±45°, else GO_STRAIGHT (a U-turn is reached by going
    left in right-hand traffic)."""
    dpsi = np.unwrap(np.asarray(headings, dtype=float))
    change = dpsi[-1] - dpsi[0]
    if change > ROUTE_TURN_RAD:
        return int(Route.GO_LEFT)
    if change < -ROUTE_TURN_RAD:
        return int(Route.GO_RIGHT)
    return int(Route.GO_STRAIGHT)


def route_command(log: EpisodeLog, i0: int) -> int:
    """The navigator's command at step ``i0`` of a logged episode: the logged ego's own route over the next 8 s
    (:func:`route_command_from_headings`)."""
    end = min(i0 + int(ROUTE_LOOKAHEAD_S * SIM_HZ), log.num_steps - 1)
    return route_command_from_headings(log.ego[i0 : end + 1, 2])


def future_world(log: EpisodeLog, i0: int) -> np.ndarray:
    """Logged future ego positions (world) at 0.25 … 5 s, [20, 2]."""
    return log.ego[i0 + STEP : i0 + FUTURE_SPAN + 1 : STEP, :2]


def make_observation(log: EpisodeLog, road_map: RoadMap, i0: int, route: int) -> dict[str, np.ndarray]:
    """What the policy sees at step ``i0`` — ego history, speed, routing command ``route`` and the BEV raster —
    from the steps up to ``i0`` only. The one observation builder: dataset frames (:func:`make_frame`) and the
    closed-loop evaluation (:mod:`dial_trl.reproduce.closed_loop`) both call it."""
    if i0 < PAST_SPAN + 1 or i0 > log.num_steps - 1:
        raise ValueError(f"step {i0} has no full 3.75 s past in a {log.num_steps}-step episode")
    origin, heading = log.ego[i0, :2], float(log.ego[i0, 2])
    c, s = np.cos(heading), np.sin(heading)
    rot = np.array([[c, s], [-s, c]])  # world → ego for vectors
    past_idx = np.arange(i0 - PAST_SPAN, i0 + 1, STEP)
    vel = log.ego[:, 4:6]
    acc = (vel[past_idx[:-1] + 1] - vel[past_idx[:-1] - 1]) * (SIM_HZ / 2.0)
    acc = np.concatenate([acc, (vel[i0 : i0 + 1] - vel[i0 - 1 : i0]) * SIM_HZ])  # no look-ahead at t = 0
    state = np.concatenate([to_ego(log.ego[past_idx, :2], origin, heading), vel[past_idx] @ rot.T, acc @ rot.T], axis=1)
    init_speed = float(np.hypot(*state[-1, 2:4]))
    trail = max(i0 - int(TRAIL_S * SIM_HZ), 0)
    bev = render_bev(
        road_map,
        origin,
        heading,
        log.ego_size,
        others_xy=log.others_xy[i0],
        others_heading=log.others_heading[i0],
        others_size=log.others_size,
        others_xy_past=log.others_xy[trail],
        others_heading_past=log.others_heading[trail],
    )
    return {
        keys.STATE: state.astype(np.float32),
        keys.INIT_SPEED: np.array([init_speed], dtype=np.float32),
        keys.ROUTE: np.array([route], dtype=np.int64),
        keys.BEV: bev,
    }


def make_frame(log: EpisodeLog, road_map: RoadMap, i0: int) -> dict[str, np.ndarray]:
    """Frame arrays for LeRobot (``observation.images.bev`` as uint8 [64, 64, 3]): the observation at ``i0``
    (:func:`make_observation`, with the logged route's command) and the logged 5 s future as ``action`` with its
    rule-derived intent."""
    if i0 < PAST_SPAN + 1 or i0 + FUTURE_SPAN > log.num_steps - 1:
        raise ValueError(f"step {i0} has no full 3.75 s past / 5 s future in a {log.num_steps}-step episode")
    obs = make_observation(log, road_map, i0, route_command(log, i0))
    future = to_ego(future_world(log, i0), log.ego[i0, :2], float(log.ego[i0, 2]))
    init_speed = torch.tensor([float(obs[keys.INIT_SPEED][0])])
    intent = int(label_intents(torch.as_tensor(future[None], dtype=torch.float32), init_speed)[0])
    return {
        **obs,
        keys.ACTION: future.astype(np.float32),
        keys.INTENT: np.array([intent], dtype=np.int64),
    }
