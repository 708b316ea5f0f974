"""Evaluation: standard-RFS metrics on the pool, best-of-K ceilings, diversity, claim statistics, the report."""

from dial_trl.evaluation.best_of_k import best_of_k_curve, expected_best_of_k, expected_best_pooled, paired_margin
from dial_trl.evaluation.cache import EvalCache
from dial_trl.evaluation.ceiling import CURVE_LABELS, proposal_ceiling
from dial_trl.evaluation.claims import ceiling_claims, multi_intent_claim, seed_margin
from dial_trl.evaluation.diversity import diversity_metrics
from dial_trl.evaluation.report import ReportInputs, render_report, write_report
from dial_trl.evaluation.rfs_eval import evaluate_on_pool
from dial_trl.evaluation.run_metrics import peak, seed_mean_curve, training_seconds
from dial_trl.evaluation.suite import evaluate_checkpoints
from dial_trl.evaluation.tasks import EvalTask, warm_cache

__all__ = [
    "CURVE_LABELS",
    "EvalCache",
    "EvalTask",
    "ReportInputs",
    "best_of_k_curve",
    "ceiling_claims",
    "diversity_metrics",
    "evaluate_checkpoints",
    "evaluate_on_pool",
    "expected_best_of_k",
    "expected_best_pooled",
    "multi_intent_claim",
    "paired_margin",
    "peak",
    "proposal_ceiling",
    "render_report",
    "seed_margin",
    "seed_mean_curve",
    "training_seconds",
    "warm_cache",
    "write_report",
]
