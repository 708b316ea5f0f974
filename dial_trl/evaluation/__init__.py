"""Evaluation metrics of a policy: the standard RFS of the deployment decode on the pool, unbiased best-of-K
estimators, diversity (DIAL Table 3) and intent adherence. The report built on them is
:mod:`dial_trl.reproduce`."""

from dial_trl.evaluation.adherence import adherence_metrics, intent_adherence
from dial_trl.evaluation.best_of_k import best_of_k_curve, expected_best_of_k, expected_best_pooled, paired_margin
from dial_trl.evaluation.diversity import diversity_metrics
from dial_trl.evaluation.rfs_eval import evaluate_on_pool

__all__ = [
    "adherence_metrics",
    "intent_adherence",
    "best_of_k_curve",
    "diversity_metrics",
    "evaluate_on_pool",
    "expected_best_of_k",
    "expected_best_pooled",
    "paired_margin",
]
