"""Rare events for the long-tail benchmark: scenes where the good maneuver is spatially distinct from the routine
one (not in DIAL; WOD-E2E is long-tail by construction, the default benchmark is routine driving).

Each event is injected into a highway-env highway episode and then left to the simulator: the logged ego stays the
ordinary IDM/MOBIL demonstrator with its per-episode style, the other vehicles stay IDM/MOBIL, so what the log shows
is what a plausible driver did. Drivers differ in how they meet an event: a share :data:`KEEPS_LANE_SHARE` of
the episodes (drawn per episode) has a driver who keeps its lane throughout — it brakes behind the stalled car or
for the cut-in and waits, as cautious drivers do — while the others change lanes when MOBIL finds a gap. Raters
(:mod:`dial_trl.benchmark.raters`) score the alternatives against the same logged traffic, so a cautious log is
often outscored by a lane change: the scenes where exploring another maneuver pays. An event draws from its own
random stream (``[seed, EVENT_STREAM]``), so the routine episodes of every other scenario are unchanged.

* ``stalled`` — a broken-down vehicle stands in the ego's lane 180–260 m ahead (beyond the first frame's view);
  the ego must change lanes around it or stop. Event step: the first step (after 4.5 s) it is within 100 m
  ahead, before MOBIL drivers start to pass it (at ~80 m).
* ``lead_brake`` — a vehicle placed 15–30 m ahead in the ego's lane leads it; from 4.5–6 s on, the first time a
  vehicle leads the ego 5–60 m ahead in its lane (the placed one, or another after a lane change), it brakes hard
  to a standstill (IDM with target speed 0: about 6 m/s², highway-env's ``ACC_MAX``). Event step: the braking
  starts.
* ``cut_in`` — a vehicle placed in a neighbour lane 10–18 m ahead of the ego paces it, then at 4.5–7 s cuts into
  the ego's lane (when 8–20 m ahead), ignoring the gap as an aggressive driver does, and slows by 2 m/s.
  Event step: the cut-in starts.

:func:`event_steps` gives the steps around the event that the RFS pool's labelled frame is drawn from: the
moments where a driver has to decide.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

#: A running dial_trl.benchmark.simulate.Simulation (not imported: simulate imports this module).
Simulation = Any

EVENTS = ("stalled", "lead_brake", "cut_in")
#: Bump when an event generator changes what it simulates; part of the content hash of builds that use events.
EVENTS_VERSION = 1
#: Share of event episodes whose driver keeps its lane throughout (module doc).
KEEPS_LANE_SHARE = 0.5
EVENT_STREAM = 424242
MIN_EVENT_S = 4.5  # the first frame needs 4 s of history (16 past states at 4 Hz) before it
#: The stalled vehicle's event: the first step it is this close ahead (MOBIL drivers start passing at ~80 m).
STALLED_EVENT_M = 100.0


@dataclass
class EventState:
    """What an event did, for the log: its kind, the step it happened at (-1: not yet / never) and the
    recording index of the vehicle involved (-1: none)."""

    kind: str
    step: int = -1
    vehicle_index: int = -1
    detail: str = ""


class Event:
    """Injects one event into a running :class:`~dial_trl.benchmark.simulate.Simulation` (see module doc)."""

    def __init__(self, kind: str, seed: int):
        if kind not in EVENTS:
            raise ValueError(f"event must be one of {EVENTS}, got {kind!r}")
        self.kind = kind
        self.rng = np.random.default_rng([seed, EVENT_STREAM])
        self.state = EventState(kind)
        self.vehicle = None
        self._trigger_s = float(self.rng.uniform(4.5, 6.0 if kind == "lead_brake" else 7.0))
        self.keeps_lane = bool(self.rng.random() < KEEPS_LANE_SHARE)

    # -- setup, before the first recorded step --------------------------------------------------------------------
    def setup(self, sim: Simulation) -> None:
        from highway_env.vehicle.behavior import IDMVehicle
        from highway_env.vehicle.kinematics import Vehicle

        road, ego = sim.road, sim.ego
        if self.keeps_lane:
            ego.enable_lane_change = False
        sim.style["keeps_lane"] = float(self.keeps_lane)
        lane_index = ego.lane_index
        lane = road.network.get_lane(lane_index)
        s_ego = lane.local_coordinates(ego.position)[0]
        if self.kind == "stalled":
            s = s_ego + float(self.rng.uniform(180.0, 260.0))
            self._clear(road, lane, s, 20.0, keep=ego)
            v = Vehicle(road, lane.position(s, 0.0), lane.heading_at(s), 0.0)  # a plain vehicle: it never acts
            road.vehicles.append(v)
            self.vehicle = v
            self.state.detail = f"stalled {s - s_ego:.0f} m ahead"
        elif self.kind == "lead_brake":
            s = s_ego + float(self.rng.uniform(15.0, 30.0))
            self._clear(road, lane, s, 25.0, keep=ego)
            v = IDMVehicle(
                road,
                lane.position(s, 0.0),
                lane.heading_at(s),
                float(ego.speed),
                target_lane_index=lane_index,
                target_speed=float(ego.speed),
                enable_lane_change=False,
            )
            road.vehicles.append(v)
            self.vehicle = v
            self.state.detail = f"lead {s - s_ego:.0f} m ahead"
        elif self.kind == "cut_in":
            sides = road.network.side_lanes(lane_index)
            if not sides:
                return
            side = sides[int(self.rng.integers(len(sides)))]
            side_lane = road.network.get_lane(side)
            s = s_ego + float(self.rng.uniform(10.0, 18.0))
            self._clear(road, side_lane, s + 30.0, 45.0, keep=ego)  # its lane free for 75 m ahead
            speed = max(float(ego.speed) - float(self.rng.uniform(0.5, 2.5)), 5.0)
            v = IDMVehicle(
                road,
                side_lane.position(s, 0.0),
                side_lane.heading_at(s),
                speed,
                target_lane_index=side,
                target_speed=speed,
                enable_lane_change=False,
            )
            road.vehicles.append(v)
            self.vehicle = v
            self.state.detail = f"cut-in from lane {side[2]} into lane {lane_index[2]}"

    @staticmethod
    def _clear(road: Any, lane: Any, s: float, margin: float, keep: Any) -> None:
        """Remove the other vehicles within ``margin`` m of arc length ``s`` on ``lane`` (room for the event)."""
        for v in list(road.vehicles):
            if v is keep:
                continue
            s_v, lat = lane.local_coordinates(v.position)
            if abs(s_v - s) < margin and abs(lat) < 2.5:
                road.vehicles.remove(v)

    # -- every step -----------------------------------------------------------------------------------------------
    def before_step(self, sim: Simulation) -> None:
        t = sim.step / 20.0
        ego = sim.ego
        if self.state.step >= 0:
            return
        if self.kind == "stalled" and self.vehicle is not None:
            ahead = self._ahead(ego, self.vehicle)
            if 0.0 < ahead <= STALLED_EVENT_M and t >= MIN_EVENT_S:
                self._fire(sim, self.vehicle)
        elif self.kind == "lead_brake" and self.vehicle is not None:
            if t < self._trigger_s:
                # at the ego's desired speed until it brakes (a policy-driven ego in the closed loop has no IDM
                # target: its current speed)
                self.vehicle.target_speed = float(getattr(ego, "target_speed", ego.speed))
                return
            # whichever vehicle leads the ego now (the placed one, unless the ego changed lanes) brakes
            front, _ = ego.road.neighbour_vehicles(ego, ego.lane_index)
            if front is not None and hasattr(front, "target_speed") and 5.0 <= self._ahead(ego, front) <= 60.0:
                front.target_speed = 0.0
                front.enable_lane_change = False
                self._fire(sim, front)
        elif self.kind == "cut_in" and self.vehicle is not None:
            v = self.vehicle
            if t < self._trigger_s:
                v.target_speed = float(ego.speed)  # pacing the ego until it cuts in
                return
            if 8.0 <= self._ahead(ego, v) <= 20.0 and v.lane_index in ego.road.network.side_lanes(ego.lane_index):
                v.target_lane_index = ego.lane_index
                v.target_speed = max(float(v.speed) - 2.0, 3.0)
                self._fire(sim, v)

    @staticmethod
    def _ahead(ego: Any, other: Any) -> float:
        """Longitudinal distance of ``other`` ahead of ``ego`` along the ego's lane (m)."""
        lane = ego.road.network.get_lane(ego.lane_index)
        return float(lane.local_coordinates(other.position)[0] - lane.local_coordinates(ego.position)[0])

    def _fire(self, sim: Simulation, vehicle: Any) -> None:
        self.state.step = sim.step
        self.state.vehicle_index = sim.vehicle_index(vehicle)


def event_steps(kind: str, event_step: int, candidates: list[int]) -> list[int]:
    """The frame steps (of ``candidates``) the RFS pool's labelled frame is drawn from: from 1.5 s before to
    0.5 s after the event (the stalled vehicle: from the event, when it is 100 m ahead, to 2 s later). Empty when
    the event never happened."""
    if event_step < 0:
        return []
    lo, hi = (event_step, event_step + 40) if kind == "stalled" else (event_step - 30, event_step + 10)
    return [i for i in candidates if lo <= i <= hi]
