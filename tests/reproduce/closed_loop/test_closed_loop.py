"""Closed-loop evaluation: the shared observation builder, the controller, sanity by construction,
reproducibility and failure reporting."""

import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from dial_trl import keys
from dial_trl.benchmark.build import PRESETS, make_tasks
from dial_trl.data import frames_to_tensordict, load_frames
from dial_trl.reproduce.closed_loop import (
    EVAL_SEED_BASE,
    ConstantVelocity,
    Demonstrator,
    EpisodeSpec,
    TrackingController,
    closed_loop_episodes,
    run_episode,
)

OBS_KEYS = (keys.STATE, keys.INIT_SPEED, keys.ROUTE, keys.BEV)


class Recorder(Demonstrator):
    """The demonstrator, keeping every observation it is shown."""

    def __init__(self):
        self.seen = {}

    def plan(self, observation):
        return None


@pytest.mark.slow
def test_closed_loop_observation_is_the_dataset_frame(smoke_benchmark):
    """The demonstrator driving a training episode in the loop is shown, at each dataset frame time, exactly the
    frame the builder wrote for it (read back from LeRobot)."""
    table = load_frames(Path(smoke_benchmark) / "train")
    train_tasks, _ = make_tasks(PRESETS["smoke"])
    checked = 0
    for e, task in enumerate(train_tasks[:3]):
        seen = {}
        run_episode(
            Recorder(),
            EpisodeSpec(task.scenario, task.seed),
            rate_plans_every=0,
            on_observation=lambda step, obs, seen=seen: seen.__setitem__(step, obs),
        )
        rows = (table.frames[keys.EPISODE_INDEX] == e).nonzero().flatten()
        steps = [80 + 20 * k for k in range(len(rows))]  # smoke frames every 1 s from 4 s
        for row, step in zip(rows.tolist(), steps, strict=True):
            assert step in seen, (task.sequence_id, step)
            got = frames_to_tensordict([seen[step]])
            for key in OBS_KEYS:
                want = table.frames[key][row : row + 1]
                assert got[key].dtype == want.dtype and torch.equal(got[key], want), (task.sequence_id, step, key)
            checked += 1
    assert checked >= 10


def _drive(controller, plan_fn, v0, seconds, heading=0.0):
    """A highway-env kinematic vehicle on an empty straight road, driven by ``controller`` along plans from
    ``plan_fn(position, heading, speed)`` (world frame, re-planned every 0.5 s); returns its states."""
    from highway_env.road.road import Road, RoadNetwork
    from highway_env.vehicle.kinematics import Vehicle

    road = Road(RoadNetwork.straight_road_network(1, length=5000.0))
    v = Vehicle(road, np.array([0.0, 0.0]), -heading, v0)  # highway-env's frame is y-down: heading and y flip
    road.vehicles.append(v)
    states = []
    for step in range(int(seconds * 20)):
        xy, h, s = np.array([v.position[0], -v.position[1]]), -float(v.heading), float(v.speed)
        if step % 10 == 0:
            controller.set_plan(plan_fn(xy, h, s), xy)
            t0 = step
        a = controller.action((step - t0) / 20, xy, h, s, v.LENGTH)
        v.act({"steering": -a["steering"], "acceleration": a["acceleration"]})
        road.step(0.05)
        states.append((*xy, h, s))
    return np.array(states)


def test_controller_tracks_a_straight_plan_and_a_circle():
    t = np.arange(1, 21)[:, None] * 0.25
    ctl = TrackingController()
    # straight at 15 m/s starting at 10 m/s, 1 m to the right of the line y = 1: converges onto it at speed
    states = _drive(ctl, lambda xy, h, s: np.concatenate([xy[0] + 15.0 * t, np.ones_like(t)], axis=1), 10.0, 8.0)
    assert abs(states[-1, 1] - 1.0) < 0.1 and abs(states[-1, 3] - 15.0) < 0.2
    # a circle of radius 40 m (left turn) at 10 m/s: the ego's distance from the centre stays close to 40 m
    ctl.reset()
    centre = np.array([0.0, 40.0])

    def arc(xy, h, s):
        phi0 = np.arctan2(xy[1] - centre[1], xy[0] - centre[0])
        phi = phi0 + 10.0 * t[:, 0] / 40.0
        return centre + 40.0 * np.stack([np.cos(phi), np.sin(phi)], axis=1)

    states = _drive(ctl, arc, 10.0, 10.0)
    radius = np.linalg.norm(states[40:, :2] - centre, axis=1)  # after 2 s of settling
    assert np.abs(radius - 40.0).max() < 0.5
    # a stop: braking at the controller's limit, speed never negative
    ctl.reset()
    states = _drive(ctl, lambda xy, h, s: np.repeat(xy[None], 20, axis=0), 20.0, 5.0)
    assert states[-1, 3] == pytest.approx(0.0, abs=1e-6) and (states[:, 3] >= 0).all()
    assert np.abs(np.diff(states[:, 3])).max() <= 8.0 * 0.05 + 1e-9


@pytest.mark.slow
def test_recipe_smoke_writes_results_resumes_and_refuses_other_settings(tmp_path, load_recipe):
    recipe = load_recipe("closed_loop")
    out = tmp_path / "cl"
    args = ["--preset", "smoke", "--policy", "stand_still", "--out", str(out), "--reference_cache", str(tmp_path / "r")]
    summary = recipe.main(args)
    assert summary["episodes"] == 2 and summary["failed"] == 0
    assert {p.name for p in out.iterdir()} >= {"episodes.jsonl", "settings.json", "closed_loop.json", "closed_loop.md"}
    assert len(list((out / "videos").glob("*.gif"))) == 2 and len(summary["videos"]) == 2
    assert "| **overall** | 2 |" in (out / "closed_loop.md").read_text()
    assert len(list((tmp_path / "r").glob("*.npy"))) == 2  # reference tracks cached
    # a second call finds both episodes done and runs none (the file keeps one line per episode)
    again = recipe.main(args)
    assert again["metrics"]["overall"]["progress_m"] == summary["metrics"]["overall"]["progress_m"]
    assert len((out / "episodes.jsonl").read_text().splitlines()) == 2
    from dial_trl.reproduce.closed_loop.results import ClosedLoopRunError

    with pytest.raises(ClosedLoopRunError, match="other settings"):
        recipe.main([*args, "--cfg_weight", "2.0"])
    with pytest.raises(SystemExit):
        recipe.main(["--preset", "smoke", "--policy", "stand_still", "--intent", "turn_left", "--out", str(out)])


def test_log_replay_tracks_the_demonstrator_on_the_highway():
    """The controller alone: replaying the demonstrator's own future as plans stays on the road, does not collide
    and makes the demonstrator's progress to within 2%."""
    from dial_trl.reproduce.closed_loop import LogReplay

    r = run_episode(LogReplay(), EpisodeSpec("highway", EVAL_SEED_BASE + 1), rate_plans_every=0)
    assert r["collision"] == 0.0 and r["off_road"] == 0.0
    assert r["progress_m"] == pytest.approx(r["reference_progress_m"], rel=0.02)


def test_a_process_that_rendered_still_dies_on_sigterm():
    """SDL catches SIGTERM by default, so a worker that had rendered a video frame survived the SIGTERM of its pool's
    shutdown and the evaluation waited for it forever (seen as a hung CI run); the simulator now turns SDL's
    signal handlers off."""
    script = (
        "import time\n"
        "from dial_trl.benchmark.scenarios import SCENARIOS\n"
        "from dial_trl.benchmark.simulate import Simulation\n"
        "from dial_trl.reproduce.closed_loop.video import render_frame\n"
        "render_frame(Simulation(SCENARIOS['merge'], 9_000_001, render=True), None)\n"
        "print('ready', flush=True)\n"
        "time.sleep(120)\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "SDL_NO_SIGNAL_HANDLERS"}
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True, env=env)
    try:
        assert proc.stdout.readline().strip() == "ready"
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=30) == -signal.SIGTERM
    finally:
        proc.kill()


def test_default_closed_loop_episodes_drive_the_six_routine_scenarios_not_the_rare_events():
    """With no scenarios named, the closed loop drives the default benchmark's six scenarios (the rare-event
    generators of the long-tail benchmark are asked for by name)."""
    names = {e.scenario for e in closed_loop_episodes(1)}
    assert names == {"highway", "merge", "two_way", "intersection", "roundabout", "u_turn"}
    events = {e.scenario for e in closed_loop_episodes(1, ["lt_stalled", "lt_cut_in"])}
    assert events == {"lt_stalled", "lt_cut_in"}


@pytest.mark.parametrize("scenario", ["lt_lead_brake", "lt_stalled", "lt_cut_in"])
def test_a_policy_drives_each_rare_event_in_the_closed_loop(scenario):
    """Once the policy took over (4 s), the lead-brake event read the ego's IDM target speed, which a tracked ego
    has not: every lt_lead_brake episode failed with an AttributeError."""
    out = run_episode(ConstantVelocity(), EpisodeSpec(scenario, EVAL_SEED_BASE + 1000))  # raised before
    assert "error" not in out
