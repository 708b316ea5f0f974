"""Closed-loop driving evaluation in highway-env: a policy plans every 0.5 s from the dataset's own
observation, a pure-pursuit + PI controller drives, IDM/MOBIL traffic reacts; collision, off-road, progress, TTC,
comfort and in-loop plan RFS per episode, aggregated with standard errors."""

from dial_trl.reproduce.closed_loop.controller import TrackingController
from dial_trl.reproduce.closed_loop.metrics import EPISODE_METRICS, aggregate, aggregate_by_scenario
from dial_trl.reproduce.closed_loop.navigation import ReferenceRoute
from dial_trl.reproduce.closed_loop.policies import (
    POLICY_KINDS,
    CheckpointPolicy,
    ClosedLoopPolicy,
    ConstantVelocity,
    Demonstrator,
    LogReplay,
    Plan,
    PolicySpec,
    StandStill,
)
from dial_trl.reproduce.closed_loop.runner import (
    EVAL_SEED_BASE,
    EpisodeError,
    EpisodeSpec,
    closed_loop_episodes,
    iter_episodes,
    run_episode,
)

__all__ = [
    "EPISODE_METRICS",
    "EVAL_SEED_BASE",
    "POLICY_KINDS",
    "CheckpointPolicy",
    "ClosedLoopPolicy",
    "ConstantVelocity",
    "Demonstrator",
    "EpisodeError",
    "LogReplay",
    "EpisodeSpec",
    "Plan",
    "PolicySpec",
    "ReferenceRoute",
    "StandStill",
    "TrackingController",
    "aggregate",
    "aggregate_by_scenario",
    "closed_loop_episodes",
    "iter_episodes",
    "run_episode",
]
