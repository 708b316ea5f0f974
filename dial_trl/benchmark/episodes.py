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
from dial_trl.benchmark.simulate import EpisodeLog, simulate_episode
from dial_trl.intents import label_intents


@dataclass
class SequenceTask:
    sequence_id: str
    scenario: str
    seed: int
    labelled: bool  # RFS pool: one rater-labelled frame instead of every frame
    frame_every_s: float = 0.5
    counterfactual_min_score: float | None = None  # training: also emit counterfactual demonstrations


@dataclass
class SequenceData:
    task: SequenceTask
    frames: list[dict[str, np.ndarray]]
    frame_times_s: list[float]
    raters: list[dict] = field(default_factory=list)  # names, scores, intents, penalties of the shown raters
    style: dict = field(default_factory=dict)
    counterfactual_frames: list[dict[str, np.ndarray]] = field(default_factory=list)
    counterfactual_info: list[dict] = field(default_factory=list)  # frame, candidate, score, intent per demo


def counterfactual_demonstrations(
    log: EpisodeLog, road_map: RoadMap, i: int, frame: dict[str, np.ndarray], *, speed_limit: float, min_score: float
) -> list[tuple[dict[str, np.ndarray], dict]]:
    """Other maneuvers from the state of frame ``i``: the rater candidates (lanes × speed profiles, scored by the
    rater rule against the logged traffic) grouped by intent; for every intent but the logged one, the
    best-scored candidate if it scores at least ``min_score`` becomes a demonstration of that intent — the same
    observation, its trajectory as ``action``."""
    cands = build_candidates(log, road_map, i, speed_limit)
    score_candidates(cands, log, road_map, i, speed_limit)
    logged = int(frame[keys.INTENT][0])
    best: dict[int, object] = {}
    for c in cands:
        if c.name == "logged" or c.intent == logged or c.score < min_score:
            continue
        if c.intent not in best or c.score > best[c.intent].score:
            best[c.intent] = c
    origin, heading = log.ego[i, :2], float(log.ego[i, 2])
    out = []
    for intent in sorted(best):
        c = best[intent]
        demo = {**frame, keys.ACTION: to_ego(c.world, origin, heading).astype(np.float32)}
        demo[keys.INTENT] = np.array([intent], dtype=np.int64)
        out.append((demo, {"candidate": c.name, "score": float(c.score), "intent": int(intent)}))
    return out


def make_sequence(task: SequenceTask) -> SequenceData:
    scenario = SCENARIOS[task.scenario]
    log = simulate_episode(scenario, task.seed)
    road_map = RoadMap(log.road)
    steps = frame_steps(log, every_s=task.frame_every_s)
    if not steps:
        raise RuntimeError(f"{task.sequence_id}: episode too short for a frame")
    rng = np.random.default_rng(task.seed + 7919)
    style = dict(log.style)
    if log.event is not None:
        style["event"] = log.event.kind if log.event.step >= 0 else "none"
        style["event_step"] = log.event.step
    if not task.labelled:
        frames = [make_frame(log, road_map, i) for i in steps]
        data = SequenceData(task, frames, [i / 20.0 for i in steps], style=style)
        if task.counterfactual_min_score is not None:
            for k, (i, fr) in enumerate(zip(steps, frames, strict=True)):
                for demo, info in counterfactual_demonstrations(
                    log,
                    road_map,
                    int(i),
                    fr,
                    speed_limit=scenario.speed_range[1],
                    min_score=task.counterfactual_min_score,
                ):
                    data.counterfactual_frames.append(demo)
                    data.counterfactual_info.append({"frame": k, **info})
        return data
    choices = steps
    if log.event is not None:  # a long-tail scene: the labelled frame is the moment of the event
        from dial_trl.benchmark.events import event_steps

        choices = event_steps(log.event.kind, log.event.step, list(steps)) or steps
    i0 = int(choices[rng.integers(len(choices))])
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
    return SequenceData(task, [frame], [i0 / 20.0], raters=raters, style=style)
