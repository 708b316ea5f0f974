"""The highway-env scenarios of the embedded benchmark and the demonstrator's per-episode driving style.

Each scenario names a registered highway-env environment (real road networks and IDM/MOBIL traffic), a config
override, an episode length, and the ranges from which the logged ego's style is drawn. The mix is chosen so that
all eight DIAL intents occur (DIAL §3.1): lane changes and speed changes on the highway, merge and two-way roads;
left/right turns and straight crossings at the intersection; exits at the roundabout (right, straight, left and
back, i.e. a U-turn); and the U-turn road.
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class Scenario:
    name: str
    env_id: str
    config: dict
    duration_s: float
    #: Demonstrator's desired speed range (m/s); re-drawn at random times to create speed changes.
    speed_range: tuple[float, float]
    #: Destination nodes the ego's route is drawn from uniformly (None: keep the env's own route).
    destinations: tuple[str, ...] | None = None
    weight: float = 1.0
    id_prefix: str = field(default="")
    #: A rare event injected into the episode (dial_trl.benchmark.events; long-tail presets only), or None.
    event: str | None = None


SCENARIOS: dict[str, Scenario] = {
    s.name: s
    for s in [
        Scenario(
            "highway",
            "highway-fast-v0",
            {"lanes_count": 4, "vehicles_count": 14, "vehicles_density": 1.2},
            20.0,
            (20.0, 32.0),
            weight=2.0,
            id_prefix="hw",
        ),
        Scenario("merge", "merge-v0", {}, 20.0, (18.0, 30.0), weight=1.0, id_prefix="mg"),
        Scenario("two_way", "two-way-v0", {}, 20.0, (14.0, 26.0), weight=1.0, id_prefix="tw"),
        Scenario(
            "intersection",
            "intersection-v0",
            {"destination": None, "initial_vehicle_count": 8, "spawn_probability": 0.0},
            16.0,
            (6.0, 11.0),
            # o1 = left, o2 = straight, o3 = right; right turns are short and rare elsewhere, so twice.
            destinations=("o1", "o2", "o3", "o3"),
            weight=2.0,
            id_prefix="ix",
        ),
        Scenario(
            "roundabout",
            "roundabout-v0",
            {},
            18.0,
            (6.0, 12.0),
            destinations=("exr", "nxr", "wxr", "sxr"),
            weight=1.5,
            id_prefix="rb",
        ),
        Scenario("u_turn", "u-turn-v0", {}, 18.0, (8.0, 14.0), weight=1.0, id_prefix="ut"),
        # Rare events on a three-lane highway (dial_trl.benchmark.events): never in the default mix (weight 0).
        *(
            Scenario(
                f"lt_{kind}",
                "highway-fast-v0",
                {"lanes_count": 3, "vehicles_count": 10, "vehicles_density": 1.0},
                14.0,
                (22.0, 30.0),
                weight=0.0,
                id_prefix=f"lt{kind[:2]}",
                event=kind,
            )
            for kind in ("stalled", "lead_brake", "cut_in")
        ),
    ]
}
#: The routine scenarios (no injected event) and their default weights: the default benchmark's mix.
ROUTINE_WEIGHTS: dict[str, float] = {n: s.weight for n, s in SCENARIOS.items() if s.event is None}

#: Ranges of the IDM/MOBIL parameters drawn per episode (class defaults in brackets).
STYLE_RANGES: dict[str, tuple[float, float]] = {
    "TIME_WANTED": (0.9, 2.2),  # desired time headway, s [1.5]
    "DISTANCE_WANTED": (7.0, 12.0),  # jam distance incl. vehicle length, m [10]
    "POLITENESS": (0.0, 0.6),  # MOBIL politeness [0]
    "LANE_CHANGE_MIN_ACC_GAIN": (0.05, 0.5),  # MOBIL threshold, m/s² [0.2]
    "COMFORT_ACC_MAX": (1.5, 3.5),  # m/s² [3]
    "COMFORT_ACC_MIN": (-5.0, -2.5),  # m/s² [-5]
}
#: Mean time between re-draws of the desired speed (s): drivers speed up and slow down, not only cruise.
SPEED_REDRAW_MEAN_S = 6.0
