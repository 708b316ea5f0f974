"""One sequence of the benchmark, end to end: simulate → cut frames → (pool only) rater annotations.

:func:`make_sequence` is what a build worker runs; it returns plain numpy data so that worker processes can hand
it to the writer.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from dial_trl import keys
from dial_trl.benchmark.bev import to_ego
from dial_trl.benchmark.frames import frame_steps, make_frame
from dial_trl.benchmark.raters import build_candidates, score_candidates, select_raters
from dial_trl.benchmark.road_map import RoadMap
from dial_trl.benchmark.scenarios import SCENARIOS
from dial_trl.benchmark.simulate import simulate_episode
from dial_trl.intents import label_intents


@dataclass
class SequenceTask:
    sequence_id: str
    scenario: str
    seed: int
    labelled: bool  # RFS pool: one rater-labelled frame instead of every frame
    frame_every_s: float = 0.5


@dataclass
class SequenceData:
    task: SequenceTask
    frames: list[dict[str, np.ndarray]]
    frame_times_s: list[float]
    raters: list[dict] = field(default_factory=list)  # names, scores, intents, penalties of the shown raters
    style: dict = field(default_factory=dict)


def make_sequence(task: SequenceTask) -> SequenceData:
    scenario = SCENARIOS[task.scenario]
    log = simulate_episode(scenario, task.seed)
    road_map = RoadMap(log.road)
    steps = frame_steps(log, every_s=task.frame_every_s)
    if not steps:
        raise RuntimeError(f"{task.sequence_id}: episode too short for a frame")
    rng = np.random.default_rng(task.seed + 7919)
    if not task.labelled:
        frames = [make_frame(log, road_map, i) for i in steps]
        return SequenceData(task, frames, [i / 20.0 for i in steps], style=dict(log.style))
    i0 = int(steps[rng.integers(len(steps))])
    frame = make_frame(log, road_map, i0)
    speed_limit = scenario.speed_range[1]
    cands = build_candidates(log, road_map, i0, speed_limit)
    score_candidates(cands, log, road_map, i0, speed_limit)
    shown = select_raters(cands, rng)
    origin, heading = log.ego[i0, :2], float(log.ego[i0, 2])
    traj = np.stack([to_ego(c.world, origin, heading) for c in shown]).astype(np.float32)
    frame[keys.RATER_TRAJECTORIES] = traj
    frame[keys.RATER_SCORES] = np.array([c.score for c in shown], dtype=np.float32)
    intents = label_intents(torch.as_tensor(traj), torch.full((3,), float(frame[keys.INIT_SPEED][0]))).tolist()
    raters = [
        {"candidate": c.name, "score": c.score, "intent": int(k), "penalties": c.penalties}
        for c, k in zip(shown, intents, strict=True)
    ]
    return SequenceData(task, [frame], [i0 / 20.0], raters=raters, style=dict(log.style))
