"""DIAL's premise, measured on a pool before any RL (DIAL §1, §4.2, Figures 1 and 3).

DIAL argues that imitation samples collapse into the demonstrated maneuver basin while raters often prefer
another maneuver, so exploring *across* maneuvers (intents) finds better trajectories than noise-level sampling.
The data-only part of that premise (P1) is whether a pool's raters prefer another maneuver at all:

    P1(frame) = ∃ rater j of another maneuver than the logged one, such that for every reference i of the logged
                maneuver — the logged trajectory itself (scored by the standard RFS) and every rater with the
                logged intent — ‖p_j(5 s) − p_i(5 s)‖ ≥ ``min_distance_m`` and s_j ≥ s_i + ``min_margin``.

The share of pool frames where it holds is reported with P2, the logged trajectory's mean standard RFS
(WOD-E2E: 8.13). The model-based parts (ordinary best-of-K against the logged trajectory, pooled-intent against
ordinary sampling, within-group spread) are computed from the best-of-K and diversity evaluations
(:mod:`dial_trl.evaluation.best_of_k`). Not in DIAL as a metric: DIAL states the premise, we measure it.
"""

from __future__ import annotations

import torch

# P1 is a property of the data (the raters against the logged maneuver), which the benchmark builder measures too:
# it lives with the intents; named here as well, where the premise's other parts are.
from dial_trl.intents import MIN_DISTANCE_M, MIN_MARGIN, another_maneuver_preferred  # noqa: F401


def within_group_spread(scores: torch.Tensor) -> torch.Tensor:
    """P5 per scene: the population std of a group's standard RFS, ``scores`` [F, K] → [F] (DIAL Figure 1: ordinary
    samples collapse, ΔRFS ≈ 0 within a group; intent groups spread)."""
    return scores.double().std(dim=-1, unbiased=False)


def multi_intent_group(pooled: torch.Tensor, samples_per_intent: int) -> torch.Tensor:
    """The K = 8·S group multi-intent GRPO would sample, from intent-major proposals ``pooled`` [F, 8, M]: the
    first ``samples_per_intent`` of each intent → [F, 8·S]."""
    return pooled[:, :, :samples_per_intent].reshape(pooled.shape[0], -1)


def other_maneuver_beats_ordinary(
    pooled: torch.Tensor,
    ordinary: torch.Tensor,
    feasible: torch.Tensor,
    logged_intent: torch.Tensor,
    samples_per_intent: int,
) -> torch.Tensor:
    """P6 per scene → bool [F]: the best multi-intent sample of a feasible intent other than the logged one beats
    the best of as many ordinary samples as the multi-intent group holds (8·S; equal budget) — whether the
    contrast within a group points toward better maneuvers.

    ``pooled`` [F, 8, M] intent-major scores, ``ordinary`` [F, N ≥ 8·S], ``feasible`` [F, 8] (the raters' intents
    and the logged one), ``logged_intent`` [F]. A scene with no feasible non-logged intent counts as False."""
    f = pooled.shape[0]
    group = pooled[:, :, :samples_per_intent]  # [F, 8, S]
    other = feasible.clone()
    other[torch.arange(f), logged_intent.reshape(f).long()] = False
    best_other = torch.where(other[:, :, None], group, torch.tensor(float("-inf"), dtype=group.dtype)).amax((1, 2))
    best_ordinary = ordinary[:, : 8 * samples_per_intent].amax(-1)
    return best_other > best_ordinary
