"""Simulate one episode of a scenario with an IDM/MOBIL demonstrator as the logged ego, recorded at 20 Hz.

The env's own ego is replaced by ``IDMVehicle.create_from(ego)`` (route kept or re-planned to a random exit), whose
style is drawn per episode (desired speed, headway, politeness, lane-change eagerness, comfort limits). The
simulation is stepped with ``road.act()`` / ``road.step(dt)`` directly, so the env's own reward and action
machinery never runs. Every vehicle's pose is recorded at every step.

highway-env draws its world with the y axis pointing down (screen coordinates), which makes its right-hand
traffic look left-handed in a standard x-right/y-up frame. The log flips y (and the headings) so that the recorded
world is a right-handed frame in which +y is to the left of a vehicle heading along +x, as in WOD-E2E. Map
geometry taken from ``road`` must go through :func:`to_world` the same way.

An episode depends on its scenario and seed only, never on what the process simulated before: highway-env's
intersection env writes IDM parameters onto the vehicle *classes* (``IDMVehicle.DISTANCE_WANTED = 7``, ...), which
would leak into every later episode of the process (so a build's content depended on how sequences were spread
over worker processes). :func:`restore_vehicle_class_defaults` puts the classes back before every episode.
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass

import numpy as np

from dial_trl.benchmark.scenarios import SPEED_REDRAW_MEAN_S, STYLE_RANGES, Scenario

SIM_HZ = 20  # recording rate; 0.25 s waypoints are every 5 steps
_CLASS_DEFAULTS: dict[type, dict[str, object]] = {}


def restore_vehicle_class_defaults() -> None:
    """Reset the upper-case class attributes of highway-env's vehicle classes to the values they had when this
    was first called in the process (before any env could change them; see module doc)."""
    import copy

    from highway_env.vehicle import behavior, controller, kinematics

    classes = [
        c
        for m in (kinematics, controller, behavior)
        for c in vars(m).values()
        if isinstance(c, type) and c.__module__ == m.__name__
    ]
    if not _CLASS_DEFAULTS:
        for c in classes:
            _CLASS_DEFAULTS[c] = {k: copy.deepcopy(v) for k, v in vars(c).items() if k.isupper() and not callable(v)}
    for c, attrs in _CLASS_DEFAULTS.items():
        for k in [k for k, v in vars(c).items() if k.isupper() and not callable(v) and k not in attrs]:
            delattr(c, k)  # set on the class later, shadowing an inherited value
        for k, v in attrs.items():
            setattr(c, k, copy.deepcopy(v))


@dataclass
class EpisodeLog:
    """Recorded episode (world frame). N steps at :data:`SIM_HZ`, M other vehicles (NaN where absent)."""

    scenario: str
    seed: int
    ego: np.ndarray  # [N, 6]: x, y, heading, speed, vx, vy
    others_xy: np.ndarray  # [N, M, 2]
    others_heading: np.ndarray  # [N, M]
    others_size: np.ndarray  # [M, 2]: length, width
    ego_size: tuple[float, float]
    style: dict[str, float]
    road: object  # the highway-env Road (network + final vehicles), for maps and rater candidates

    @property
    def num_steps(self) -> int:
        return self.ego.shape[0]


def to_world(xy: np.ndarray) -> np.ndarray:
    """highway-env coordinates → the log's right-handed world frame (y flipped)."""
    out = np.array(xy, dtype=float, copy=True)
    out[..., 1] *= -1.0
    return out


def _make_env(scenario: Scenario, seed: int):
    os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import gymnasium as gym
        import highway_env  # noqa: F401  (registers the envs)

        env = gym.make(scenario.env_id)
        env.unwrapped.configure({**scenario.config, "simulation_frequency": SIM_HZ, "policy_frequency": SIM_HZ})
        env.reset(seed=seed)
    return env.unwrapped


def simulate_episode(scenario: Scenario, seed: int) -> EpisodeLog:
    """Run ``scenario`` for its duration with a randomised demonstrator; deterministic for ``seed``."""
    from highway_env.vehicle.behavior import IDMVehicle

    rng = np.random.default_rng(seed)
    restore_vehicle_class_defaults()
    env = _make_env(scenario, seed)
    road = env.road
    old = env.vehicle
    ego = IDMVehicle.create_from(old)
    style = {k: float(rng.uniform(*r)) for k, r in STYLE_RANGES.items()}
    for k, v in style.items():
        setattr(ego, k, v)
    ego.target_speed = float(rng.uniform(*scenario.speed_range))
    style["target_speed"] = ego.target_speed
    if scenario.destinations:
        dest = str(rng.choice(scenario.destinations))
        ego.route = None
        ego.plan_route_to(dest)
        style["destination"] = dest  # type: ignore[assignment]
    road.vehicles[road.vehicles.index(old)] = ego
    env.vehicle = ego
    env.controlled_vehicles = [ego]

    n = int(round(scenario.duration_s * SIM_HZ)) + 1
    dt = 1.0 / SIM_HZ
    ids: dict[int, int] = {}
    seen: list = []  # keeps every recorded vehicle alive, so that no new vehicle can reuse an id() of an old one
    sizes: list[tuple[float, float]] = []
    ego_log = np.zeros((n, 6))
    frames: list[list[tuple[int, float, float, float]]] = []
    next_redraw = rng.exponential(SPEED_REDRAW_MEAN_S)
    for step in range(n):
        t = step * dt
        ego_log[step] = [ego.position[0], -ego.position[1], -ego.heading, ego.speed, ego.velocity[0], -ego.velocity[1]]
        row = []
        for v in road.vehicles:
            if v is ego:
                continue
            j = ids.setdefault(id(v), len(ids))
            if j == len(sizes):
                seen.append(v)
                sizes.append((float(v.LENGTH), float(v.WIDTH)))
            row.append((j, float(v.position[0]), -float(v.position[1]), -float(v.heading)))
        frames.append(row)
        if step == n - 1:
            break
        if t >= next_redraw:
            ego.target_speed = float(rng.uniform(*scenario.speed_range))
            next_redraw = t + rng.exponential(SPEED_REDRAW_MEAN_S)
        road.act()
        road.step(dt)
    m = max(len(sizes), 1)
    xy = np.full((n, m, 2), np.nan)
    heading = np.full((n, m), np.nan)
    for step, row in enumerate(frames):
        for j, x, y, h in row:
            xy[step, j] = (x, y)
            heading[step, j] = h
    others_size = np.array(sizes, dtype=float).reshape(-1, 2) if sizes else np.full((1, 2), np.nan)
    return EpisodeLog(
        scenario.name, seed, ego_log, xy, heading, others_size, (float(ego.LENGTH), float(ego.WIDTH)), style, road
    )
