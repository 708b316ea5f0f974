"""Closed-loop episodes: the policy plans every 0.5 s, a tracking controller drives highway-env.

One episode of scenario X with seed s (:func:`run_episode`):

1. the scenario is simulated exactly as the benchmark builder does (:class:`dial_trl.benchmark.simulate.
   Simulation`), the IDM/MOBIL demonstrator driving, for the first :data:`HANDOVER_S` = 4 s (the history a frame
   needs; dataset frames start at the same time);
2. the ego is handed to the policy: every 0.5 s the observation is cut from the record so far by the dataset's own
   builder (:func:`dial_trl.benchmark.frames.make_observation`, routing command from the reference route,
   :mod:`dial_trl.reproduce.closed_loop.navigation`), the policy returns a 5 s plan, and the tracking controller
   (:mod:`dial_trl.reproduce.closed_loop.controller`) follows its first 0.5 s at 20 Hz while the other vehicles react
   with IDM/MOBIL;
3. the episode ends at the scenario's duration or at the first collision; its metrics are computed from the record
   (:mod:`dial_trl.reproduce.closed_loop.metrics`).

Episodes are deterministic for (scenario, seed, policy). Evaluation seeds (:func:`closed_loop_episodes`) come from
a range the benchmark builder never uses for training or pool sequences. :func:`evaluate` runs episodes in worker
processes; an episode whose policy raises is reported with its scenario, seed and step, and the rest continue.
"""

from __future__ import annotations

import dataclasses
import math
import multiprocessing as mp
import os
import traceback
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dial_trl import keys
from dial_trl.benchmark.bev import to_ego
from dial_trl.benchmark.frames import FUTURE_SPAN, make_observation
from dial_trl.benchmark.raters import build_candidates, route_roads, score_candidates, select_raters
from dial_trl.benchmark.road_map import RoadMap
from dial_trl.benchmark.scenarios import ROUTINE_WEIGHTS, SCENARIOS
from dial_trl.benchmark.simulate import SIM_HZ, EpisodeLog, Simulation, simulate_episode
from dial_trl.reproduce.closed_loop.controller import TrackingController
from dial_trl.reproduce.closed_loop.metrics import kinematics, min_time_to_collision, off_road
from dial_trl.reproduce.closed_loop.navigation import ReferenceRoute
from dial_trl.reproduce.closed_loop.policies import ClosedLoopPolicy, PolicySpec

HANDOVER_S = 4.0  # the first frame time of the dataset (frames need 3.75 s of history plus one step)
PLAN_EVERY_S = 0.5  # DIAL / WOD-E2E frames are 0.5 s apart; one plan per frame time
#: Evaluation seeds: ``EVAL_SEED_BASE + i``. The builder's seeds are ``seed · 10_000_019 + {0, 5_000_000} + i``
#: for training and pool sequences, so this range is disjoint from every build with seed 0 and fewer than
#: 4,000,000 sequences per split (tests check the default builds).
EVAL_SEED_BASE = 9_000_000


@dataclasses.dataclass(frozen=True)
class EpisodeSpec:
    scenario: str
    seed: int
    video: bool = False


class EpisodeError(RuntimeError):
    """The policy (or the simulation) failed in an episode; the message names the scenario, seed and step."""


def closed_loop_episodes(
    episodes_per_scenario: int, scenarios: Sequence[str] | None = None, *, videos_per_scenario: int = 0
) -> list[EpisodeSpec]:
    """``episodes_per_scenario`` held-out episodes of each scenario (by default the default benchmark's six routine
    scenarios; the long-tail benchmark's rare events are driven when named), scenario-major; the first
    ``videos_per_scenario`` of each scenario are recorded."""
    names = list(scenarios) if scenarios else list(ROUTINE_WEIGHTS)
    unknown = [n for n in names if n not in SCENARIOS]
    if unknown:
        raise ValueError(f"unknown scenario(s) {unknown}; the benchmark has {list(SCENARIOS)}")
    if episodes_per_scenario < 1:
        raise ValueError("episodes_per_scenario must be at least 1")
    out = []
    for k, name in enumerate(sorted(names)):
        for i in range(episodes_per_scenario):
            out.append(EpisodeSpec(name, EVAL_SEED_BASE + 1000 * k + i, video=i < videos_per_scenario))
    return out


@dataclasses.dataclass
class PlanRecord:
    step: int  # simulation step at which it was made
    trajectory: np.ndarray  # [20, 2] ego frame at that step
    intent: int | None
    reference_step: int  # the ego's match on the reference route then


def _plan_rfs(
    log: EpisodeLog,
    road_map: RoadMap,
    plans: Sequence[PlanRecord],
    reference: np.ndarray,
    *,
    speed_limit: float,
    every: int,
) -> list[float]:
    """Standard RFS of every ``every``-th plan with 5 s of recorded future, against three rater trajectories that
    the benchmark's rater rule builds from the visited state: lane-following candidates scored against the other
    vehicles' recorded futures, the map, and the reference route (route compliance). Unlike a dataset frame,
    the executed future is not a candidate, so a plan is never rated against what it made happen itself."""
    from dial_trl.rewards.rfs import rater_feedback_score

    scores = []
    for k, p in enumerate(plans):
        if k % every or p.step + FUTURE_SPAN > log.num_steps - 1:
            continue
        cands = [c for c in build_candidates(log, road_map, p.step, speed_limit) if c.name != "logged"]
        route = route_roads(road_map, reference, p.reference_step)
        score_candidates(cands, log, road_map, p.step, speed_limit, route=route)
        shown = select_raters(cands, np.random.default_rng(7919 + p.step))
        origin, heading = log.ego[p.step, :2], float(log.ego[p.step, 2])
        raters = torch.as_tensor(np.stack([to_ego(c.world, origin, heading) for c in shown]), dtype=torch.float32)
        v0 = float(np.hypot(*log.ego[p.step, 4:6]))
        r = rater_feedback_score(
            torch.as_tensor(p.trajectory, dtype=torch.float32)[None],
            raters[None],
            torch.tensor([[c.score for c in shown]], dtype=torch.float32),
            torch.tensor([v0]),
        )
        scores.append(float(r.score[0]))
    return scores


def _drive(
    policy: ClosedLoopPolicy,
    spec: EpisodeSpec,
    sim: Simulation,
    *,
    handover: int,
    road_map: RoadMap,
    route: ReferenceRoute,
    reference: np.ndarray,
    controller: TrackingController,
    record: bool,
    on_observation: Callable[[int, dict], None] | None,
) -> tuple[list[PlanRecord], list[np.ndarray], int | None]:
    """Drive ``sim`` from the handover to the end or a crash: a plan every :data:`PLAN_EVERY_S` seconds, the
    controller tracking it in between (or the policy driving itself) → (the plans, the video frames when
    ``record``, the step of the first collision). A failure inside is an :class:`EpisodeError` naming the episode
    and the step."""
    every = int(round(PLAN_EVERY_S * SIM_HZ))
    last = sim.num_steps - 1
    plans: list[PlanRecord] = []
    frames: list[np.ndarray] = []
    plan_world = None
    t_plan = 0
    collided_at = None
    try:
        while True:
            xy, heading, speed = sim.ego_state()
            route.locate(xy)
            if (sim.step - handover) % every == 0 and sim.step < last:
                obs = make_observation(sim.log(), road_map, sim.step, route.route_command())
                if on_observation is not None:
                    on_observation(sim.step, obs)
                if hasattr(policy, "set_reference_future"):  # log replay: the demonstrator's next 5 s
                    j = route.index + np.arange(1, keys.FUTURE_STEPS + 1) * (SIM_HZ // 4)
                    fut = reference[np.minimum(j, len(reference) - 1), :2]
                    policy.set_reference_future(to_ego(fut, xy, heading))
                record_, world = _plan(policy, obs, step=sim.step, route_index=route.index, xy=xy, heading=heading)
                if world is not None:
                    plan_world = world
                    controller.set_plan(plan_world, xy)
                plans.append(record_)
                t_plan = sim.step
            if record:
                from dial_trl.reproduce.closed_loop.video import render_frame

                frames.append(render_frame(sim, plan_world))  # every other step
            if sim.step >= last or sim.crashed:
                break
            action = None
            if not policy.drives_itself:
                action = controller.action((sim.step - t_plan) / SIM_HZ, xy, heading, speed, float(sim.ego.LENGTH))
            sim.advance(action)
            if sim.crashed and collided_at is None:
                collided_at = sim.step
    except Exception as err:
        raise EpisodeError(
            f"{spec.scenario} seed {spec.seed}, step {sim.step} (t = {sim.step / SIM_HZ:.2f} s): "
            f"{type(err).__name__}: {err}"
        ) from err
    return plans, frames, collided_at


def run_episode(
    policy: ClosedLoopPolicy,
    spec: EpisodeSpec,
    *,
    controller: TrackingController | None = None,
    rate_plans_every: int = 4,
    reference: np.ndarray | None = None,
    video_path: str | Path | None = None,
    on_observation: Callable[[int, dict], None] | None = None,
) -> dict[str, Any]:
    """One closed-loop episode (module doc) → its metrics and plans.

    ``rate_plans_every``: score every n-th plan's RFS (0: none; rating costs about as much as the plan).
    ``reference``: the demonstrator's ego track of this episode ([N, 6], e.g. cached); simulated when omitted.
    ``on_observation(step, observation)`` sees every observation (tests, debugging).
    """
    scenario = SCENARIOS[spec.scenario]
    if reference is None:
        reference = simulate_episode(scenario, spec.seed).ego
    controller = controller or TrackingController(dt=1.0 / SIM_HZ)
    controller.reset()
    record = video_path is not None
    sim, handover = _handed_over(policy, spec, render=record)
    road_map = RoadMap(sim.road)
    last = sim.num_steps - 1
    route = ReferenceRoute(reference, handover)
    progress0 = route.progress(sim.ego_state()[0])
    plans, frames, collided_at = _drive(
        policy,
        spec,
        sim,
        handover=handover,
        road_map=road_map,
        route=route,
        reference=reference,
        controller=controller,
        record=record,
        on_observation=on_observation,
    )
    log = sim.log()
    end = sim.step
    progress = route.progress(log.ego[end, :2]) - progress0
    ref_progress = float(route.s[min(last, len(reference) - 1)] - route.s[handover])
    if policy.drives_itself:  # its executed future is its plan
        _executed_as_plans(log, plans, end)
    rfs = (
        _plan_rfs(log, road_map, plans, reference, speed_limit=scenario.speed_range[1], every=rate_plans_every)
        if rate_plans_every
        else []
    )
    out = _episode_metrics(
        spec,
        log,
        road_map,
        handover=handover,
        end=end,
        collided_at=collided_at,
        progress=progress,
        ref_progress=ref_progress,
    )
    out.update(
        {
            "plan_rfs": float(np.mean(rfs)) if rfs else math.nan,
            "plans_rated": len(rfs),
            "plans": len(plans),
            "duration_s": (end - handover) / SIM_HZ,
            "intents": [p.intent for p in plans if p.intent is not None],
        }
    )
    if record:
        from dial_trl.reproduce.closed_loop.video import write_video

        out["video"] = str(write_video(frames, video_path))
    return out


def _handed_over(policy: ClosedLoopPolicy, spec: EpisodeSpec, *, render: bool) -> tuple[Simulation, int]:
    """The episode simulated with its demonstrator up to the hand-over, then handed to ``policy`` (unless it
    drives itself): (the simulation, the hand-over step)."""
    sim = Simulation(SCENARIOS[spec.scenario], spec.seed, render=render)
    handover = int(round(HANDOVER_S * SIM_HZ))
    if handover >= sim.num_steps - 1:
        raise EpisodeError(f"{spec.scenario} seed {spec.seed}: episode shorter than the {HANDOVER_S} s hand-over")
    while sim.step < handover:
        sim.advance()
    if not policy.drives_itself:
        sim.take_over()
    return sim, handover


def _plan(
    policy: ClosedLoopPolicy, obs: dict, *, step: int, route_index: int, xy: np.ndarray, heading: float
) -> tuple[PlanRecord, np.ndarray | None]:
    """The policy's plan at ``step``: its record and, for a policy that plans, its waypoints in the world (None for
    one that drives itself). A plan that is not 20 finite (x, y) waypoints is refused."""
    plan = policy.plan(obs)
    if policy.drives_itself:
        return PlanRecord(step, np.zeros((keys.FUTURE_STEPS, 2), np.float32), None, route_index), None
    traj = np.asarray(plan.trajectory, dtype=float)
    if traj.shape != (keys.FUTURE_STEPS, keys.WAYPOINT_DIM) or not np.isfinite(traj).all():
        raise ValueError(f"the policy returned a plan of shape {traj.shape} (finite [20, 2] needed)")
    c, s = np.cos(heading), np.sin(heading)
    world = xy + traj @ np.array([[c, s], [-s, c]])
    return PlanRecord(step, traj.astype(np.float32), plan.intent, route_index), world


def _executed_as_plans(log: EpisodeLog, plans: list[PlanRecord], end: int) -> None:
    """A self-driving policy's plans are what it then drove: the executed 5 s after each plan (where recorded)."""
    for p in plans:
        if p.step + FUTURE_SPAN <= end:
            o, h = log.ego[p.step, :2], float(log.ego[p.step, 2])
            p.trajectory = to_ego(log.ego[p.step + 5 : p.step + FUTURE_SPAN + 1 : 5, :2], o, h).astype(np.float32)


def _episode_metrics(
    spec: EpisodeSpec,
    log: EpisodeLog,
    road_map: RoadMap,
    *,
    handover: int,
    end: int,
    collided_at: int | None,
    progress: float,
    ref_progress: float,
) -> dict[str, Any]:
    """The episode's driving metrics after the hand-over (:mod:`~dial_trl.reproduce.closed_loop.metrics`)."""
    jerk, lat = kinematics(log, handover, end)
    return {
        "scenario": spec.scenario,
        "seed": spec.seed,
        "collision": float(collided_at is not None),
        "time_to_collision_s": (collided_at - handover) / SIM_HZ if collided_at is not None else math.nan,
        "off_road": float(off_road(road_map, log, handover, end)),
        "progress_m": progress,
        "distance_m": float(np.linalg.norm(np.diff(log.ego[handover : end + 1, :2], axis=0), axis=1).sum()),
        "reference_progress_m": ref_progress,
        "route_completion": float(np.clip(progress / ref_progress, 0.0, 1.0)) if ref_progress > 1.0 else math.nan,
        "min_ttc_s": 0.0 if collided_at is not None else min_time_to_collision(log, handover, end),
        "mean_abs_jerk": jerk,
        "mean_abs_lat_acc": lat,
    }


# --- many episodes, in worker processes ---------------------------------------------------------------------


_WORKER: dict[str, Any] = {}


def reference_track(spec: EpisodeSpec, cache_dir: str | Path | None = None) -> np.ndarray:
    """The demonstrator's ego track [N, 6] of episode ``spec`` (simulated; or read from / written to
    ``cache_dir``, keyed by scenario, seed, benchmark version and highway-env version)."""
    from importlib.metadata import version

    from dial_trl.benchmark.build import BENCHMARK_VERSION

    if cache_dir is None:
        return simulate_episode(SCENARIOS[spec.scenario], spec.seed).ego
    path = Path(cache_dir) / f"{spec.scenario}-{spec.seed}-b{BENCHMARK_VERSION}-h{version('highway-env')}.npy"
    if path.exists():
        return np.load(path)
    track = simulate_episode(SCENARIOS[spec.scenario], spec.seed).ego
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.npy")
    np.save(tmp, track)
    os.replace(tmp, path)
    return track


def _init_worker(spec: PolicySpec, threads: int, options: dict) -> None:
    from dial_trl.runtime.threads import configure_threads

    configure_threads(threads)
    _WORKER["policy"] = spec.build()
    _WORKER["options"] = options


def _safe_episode(policy: ClosedLoopPolicy, ep: EpisodeSpec, options: dict) -> dict[str, Any]:
    video_dir = options.get("video_dir")
    path = Path(video_dir) / f"{ep.scenario}-{ep.seed}.{options.get('video_format', 'gif')}" if ep.video else None
    try:
        reference = reference_track(ep, options.get("reference_dir"))
        return run_episode(
            policy, ep, rate_plans_every=options.get("rate_plans_every", 4), video_path=path, reference=reference
        )
    except Exception as err:  # one failing episode never stops the evaluation
        return {
            "scenario": ep.scenario,
            "seed": ep.seed,
            "error": str(err),
            "traceback": traceback.format_exc(limit=4),
        }


def _worker_episode(ep: EpisodeSpec) -> dict[str, Any]:
    return _safe_episode(_WORKER["policy"], ep, _WORKER["options"])


def iter_episodes(
    policy: ClosedLoopPolicy | PolicySpec,
    episodes: Sequence[EpisodeSpec],
    *,
    workers: int = 1,
    threads: int = 1,
    rate_plans_every: int = 4,
    video_dir: str | Path | None = None,
    video_format: str = "gif",
    reference_dir: str | Path | None = None,
) -> Iterator[dict[str, Any]]:
    """Run ``episodes`` and yield each result as it finishes (in order). ``workers`` > 1 needs a
    :class:`PolicySpec` (each worker process builds its own policy, with ``threads`` torch threads); a policy
    object runs in this process. Failed episodes yield ``{"scenario", "seed", "error", "traceback"}``.
    ``reference_dir`` caches the demonstrator's reference tracks (:func:`reference_track`) between runs."""
    options = {
        "rate_plans_every": rate_plans_every,
        "video_dir": video_dir,
        "video_format": video_format,
        "reference_dir": reference_dir,
    }
    if workers <= 1:
        built = policy.build() if isinstance(policy, PolicySpec) else policy
        for ep in episodes:
            yield _safe_episode(built, ep, options)
        return
    if not isinstance(policy, PolicySpec):
        raise ValueError("parallel workers build their own policy: pass a PolicySpec, or workers=1")
    # spawn, not fork: the parent may have torch threads running (see dial_trl.benchmark.build)
    pool = mp.get_context("spawn").Pool(workers, initializer=_init_worker, initargs=(policy, threads, options))
    try:
        yield from pool.imap(_worker_episode, episodes, chunksize=1)
        pool.close()  # done: the workers exit on their own
    except BaseException:  # an error, Ctrl-C or a consumer that stopped early: stop the workers now
        pool.terminate()
        raise
    finally:
        pool.join()
