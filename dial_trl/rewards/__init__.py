"""Rewards and metrics: the WOD-E2E Rater Feedback Score and DIAL's shaped training variant."""

from dial_trl.rewards.rfs import (
    DENSE_ANCHORS_S,
    REWARD_VARIANTS,
    STANDARD_ANCHORS_S,
    PaddedRaters,
    RFSResult,
    make_reward_fn,
    pad_rater_trajectories,
    rater_feedback_score,
    shaped_rfs,
    summarize_rfs,
)

__all__ = [
    "DENSE_ANCHORS_S",
    "REWARD_VARIANTS",
    "STANDARD_ANCHORS_S",
    "PaddedRaters",
    "RFSResult",
    "make_reward_fn",
    "pad_rater_trajectories",
    "rater_feedback_score",
    "shaped_rfs",
    "summarize_rfs",
]
