"""Evaluation: standard-RFS metrics on the pool, best-of-K ceilings, diversity, tables and plots."""

from dial_trl.evaluation.best_of_k import best_of_k_curve, expected_best_of_k, expected_best_pooled, paired_margin
from dial_trl.evaluation.diversity import diversity_metrics
from dial_trl.evaluation.rfs_eval import decode, deployment_trajectories, evaluate_on_pool

__all__ = [
    "best_of_k_curve",
    "decode",
    "deployment_trajectories",
    "diversity_metrics",
    "evaluate_on_pool",
    "expected_best_of_k",
    "expected_best_pooled",
    "paired_margin",
]
