"""Simulate one episode of a scenario with an IDM/MOBIL demonstrator as the logged ego, recorded at 20 Hz.

The env's own ego is replaced by ``IDMVehicle.create_from(ego)`` (route kept or re-planned to a random exit), whose
style is drawn per episode (desired speed, headway, politeness, lane-change eagerness, comfort limits). The
simulation is stepped with ``road.act()`` / ``road.step(dt)`` directly (:class:`Simulation`), so the env's own
reward and action machinery never runs; a closed-loop evaluation takes the ego over from the demonstrator
(:meth:`Simulation.take_over`) and drives it with its own controller. Every vehicle's pose is recorded at every step.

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
    event: object | None = None  # dial_trl.benchmark.events.EventState of a long-tail scenario

    @property
    def num_steps(self) -> int:
        return self.ego.shape[0]


def to_world(xy: np.ndarray) -> np.ndarray:
    """highway-env coordinates → the log's right-handed world frame (y flipped)."""
    out = np.array(xy, dtype=float, copy=True)
    out[..., 1] *= -1.0
    return out


def _make_env(scenario: Scenario, seed: int, render: bool = False):
    os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")
    # SDL catches SIGINT and SIGTERM by default: a process that ever rendered would then survive a SIGTERM, and a
    # worker pool shutting down (multiprocessing terminates its workers) would wait for it forever.
    os.environ.setdefault("SDL_NO_SIGNAL_HANDLERS", "1")
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import gymnasium as gym
        import highway_env  # noqa: F401  (registers the envs)

        env = gym.make(scenario.env_id, render_mode="rgb_array" if render else None)
        extra = {"offscreen_rendering": True} if render else {}  # rendering never changes the simulation
        env.unwrapped.configure(
            {**scenario.config, "simulation_frequency": SIM_HZ, "policy_frequency": SIM_HZ, **extra}
        )
        env.reset(seed=seed)
    return env.unwrapped


class Simulation:
    """One episode of ``scenario`` stepped one 1/20 s step at a time, deterministic for ``seed``.

    The ego starts as the randomised IDM/MOBIL demonstrator (the logged driver). :meth:`take_over` hands it to an
    external controller: the ego becomes a plain kinematic bicycle (highway-env's ``Vehicle``) driven by the
    ``{"steering", "acceleration"}`` actions given to :meth:`advance`, while the other vehicles keep reacting to it
    with IDM/MOBIL. :meth:`log` is the :class:`EpisodeLog` of the steps recorded so far, so the dataset's frames
    and a closed-loop policy's observations are cut by the same code from the same kind of record.
    """

    def __init__(self, scenario: Scenario, seed: int, *, render: bool = False):
        from highway_env.vehicle.behavior import IDMVehicle

        self.scenario = scenario
        self.seed = seed
        self.rng = np.random.default_rng(seed)
        restore_vehicle_class_defaults()
        self.env = env = _make_env(scenario, seed, render)
        self.road = env.road
        old = env.vehicle
        ego = IDMVehicle.create_from(old)
        style = {k: float(self.rng.uniform(*r)) for k, r in STYLE_RANGES.items()}
        for k, v in style.items():
            setattr(ego, k, v)
        ego.target_speed = float(self.rng.uniform(*scenario.speed_range))
        style["target_speed"] = ego.target_speed
        if scenario.destinations:
            dest = str(self.rng.choice(scenario.destinations))
            ego.route = None
            ego.plan_route_to(dest)
            style["destination"] = dest  # type: ignore[assignment]
        self.road.vehicles[self.road.vehicles.index(old)] = ego
        env.vehicle = ego
        env.controlled_vehicles = [ego]
        self.ego = ego
        self.style = style
        self.num_steps = int(round(scenario.duration_s * SIM_HZ)) + 1  # the logged episode's length
        self.step = 0  # index of the current (latest recorded) state
        self.taken_over = False
        self._ids: dict[int, int] = {}
        self._seen: list = []  # keeps every recorded vehicle alive, so no new vehicle can reuse an id() of an old one
        self._sizes: list[tuple[float, float]] = []
        self._ego_rows: list[list[float]] = []
        self._frames: list[list[tuple[int, float, float, float]]] = []
        self._next_redraw = self.rng.exponential(SPEED_REDRAW_MEAN_S)
        self.event = None
        if scenario.event is not None:
            from dial_trl.benchmark.events import Event

            self.event = Event(scenario.event, seed)
            self.event.setup(self)
        self._record()

    def vehicle_index(self, vehicle: object) -> int:
        """The recording index of ``vehicle`` (its column in :attr:`EpisodeLog.others_xy`); -1 for the ego."""
        if vehicle is self.ego:
            return -1
        return self._ids.get(id(vehicle), -1)

    def _record(self) -> None:
        ego = self.ego
        self._ego_rows.append(
            [ego.position[0], -ego.position[1], -ego.heading, ego.speed, ego.velocity[0], -ego.velocity[1]]
        )
        row = []
        for v in self.road.vehicles:
            if v is ego:
                continue
            j = self._ids.setdefault(id(v), len(self._ids))
            if j == len(self._sizes):
                self._seen.append(v)
                self._sizes.append((float(v.LENGTH), float(v.WIDTH)))
            row.append((j, float(v.position[0]), -float(v.position[1]), -float(v.heading)))
        self._frames.append(row)

    def take_over(self) -> None:
        """Replace the demonstrator by a kinematic vehicle in the same state, driven by :meth:`advance`'s actions."""
        from highway_env.vehicle.kinematics import Vehicle

        old = self.ego
        ego = Vehicle(self.road, np.array(old.position, dtype=float), float(old.heading), float(old.speed))
        ego.LENGTH, ego.WIDTH = old.LENGTH, old.WIDTH
        self.road.vehicles[self.road.vehicles.index(old)] = ego
        self.env.vehicle = ego
        self.env.controlled_vehicles = [ego]
        self._ids[id(ego)] = self._ids.get(id(old), -1)  # never listed as another vehicle
        self._seen.append(old)
        self.ego = ego
        self.taken_over = True

    def advance(self, action: dict[str, float] | None = None) -> None:
        """One simulation step: the demonstrator's occasional change of desired speed (before :meth:`take_over`),
        every vehicle's behaviour, then ``action`` for a taken-over ego, integration, collisions; then record.

        ``action`` is in the log's right-handed frame: ``steering`` (rad) > 0 turns left, ``acceleration`` m/s²
        (highway-env's y-down frame turns the other way, so the steering sign is flipped for it)."""
        if self.taken_over:
            if action is None:
                raise ValueError("a taken-over ego needs an action {'steering', 'acceleration'} every step")
        elif self.step * (1.0 / SIM_HZ) >= self._next_redraw:  # t = step · dt, computed as the build always did
            self.ego.target_speed = float(self.rng.uniform(*self.scenario.speed_range))
            self._next_redraw = self.step * (1.0 / SIM_HZ) + self.rng.exponential(SPEED_REDRAW_MEAN_S)
        if self.event is not None:
            self.event.before_step(self)
        self.road.act()
        if self.taken_over:
            self.ego.act({"steering": -float(action["steering"]), "acceleration": float(action["acceleration"])})
        self.road.step(1.0 / SIM_HZ)
        self.step += 1
        self._record()

    @property
    def crashed(self) -> bool:
        return bool(self.ego.crashed)

    def ego_state(self) -> tuple[np.ndarray, float, float]:
        """(position [2], heading, speed) of the ego now, in the log's world frame."""
        ego = self.ego
        return np.array([ego.position[0], -ego.position[1]]), -float(ego.heading), float(ego.speed)

    def log(self) -> EpisodeLog:
        """The recorded steps 0 … :attr:`step` as an :class:`EpisodeLog`."""
        n = len(self._ego_rows)
        m = max(len(self._sizes), 1)
        xy = np.full((n, m, 2), np.nan)
        heading = np.full((n, m), np.nan)
        for step, row in enumerate(self._frames):
            for j, x, y, h in row:
                xy[step, j] = (x, y)
                heading[step, j] = h
        sizes = self._sizes
        others_size = np.array(sizes, dtype=float).reshape(-1, 2) if sizes else np.full((1, 2), np.nan)
        return EpisodeLog(
            self.scenario.name,
            self.seed,
            np.array(self._ego_rows, dtype=float).reshape(n, 6),
            xy,
            heading,
            others_size,
            (float(self.ego.LENGTH), float(self.ego.WIDTH)),
            dict(self.style),
            self.road,
            None if self.event is None else self.event.state,
        )


def simulate_episode(scenario: Scenario, seed: int) -> EpisodeLog:
    """Run ``scenario`` for its duration with a randomised demonstrator; deterministic for ``seed``."""
    sim = Simulation(scenario, seed)
    while sim.step < sim.num_steps - 1:
        sim.advance()
    return sim.log()
