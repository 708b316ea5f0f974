"""The driving-intent vocabulary and its rule-based labeler (DIAL §3.1).

DIAL conditions the flow head on one of eight intents "inferred from trajectory geometry using displacement,
heading change, lateral shift, and speed change", plus a NULL placeholder for classifier-free guidance. The
labeler below uses only a trajectory's positions and the initial speed, so the same rule labels logged futures,
rater trajectories and model samples.

Features of a trajectory p_1 … p_20 (ego frame, 4 Hz, origin p_0 = (0, 0) prepended, heading 0 at t = 0):

- path length L = Σ ‖p_k − p_{k−1}‖;
- heading change Δψ: the sum of wrapped differences between consecutive segment headings, starting from the ego's
  heading 0, ignoring segments shorter than :data:`MIN_SEGMENT_M` (their direction is noise);
- lateral shift: the signed offset of p_20 from the constant-curvature arc of length L that turns by Δψ, measured
  along the normal of the final heading — a lane change shifts off that arc, following a curved lane does not;
- speed change Δv = v_end − v_0, with v_end = ‖p_20 − p_18‖ / 0.5 s.

Priority (first match wins): U-turn > turn > lane change > accelerate/decelerate > cruise. Geometry-based
intents need L >= :data:`MIN_MANEUVER_PATH_M`, so a stopped or creeping vehicle is never "turning" from noise.
"""

from __future__ import annotations

import math
from enum import IntEnum

import torch


class Intent(IntEnum):
    """DIAL's eight intents; NULL is the CFG placeholder and never a label."""

    CRUISE = 0
    LANE_CHANGE_LEFT = 1
    LANE_CHANGE_RIGHT = 2
    TURN_LEFT = 3
    TURN_RIGHT = 4
    U_TURN = 5
    ACCELERATE = 6
    DECELERATE = 7
    NULL = 8


class Route(IntEnum):
    """WOD-E2E routing command (``E2EDFrame.intent``), the benchmark's ``observation.route``."""

    UNKNOWN = 0
    GO_STRAIGHT = 1
    GO_LEFT = 2
    GO_RIGHT = 3


NUM_INTENTS = 8  #: labels 0 … 7
NULL_INTENT = int(Intent.NULL)  #: the unconditional (CFG) id
INTENT_NAMES: tuple[str, ...] = tuple(i.name.lower() for i in Intent if i != Intent.NULL)

WAYPOINT_DT_S = 0.25  # 4 Hz
#: A segment shorter than this (0.4 m/s over 0.25 s) has no reliable direction.
MIN_SEGMENT_M = 0.1
#: Turns, U-turns and lane changes need real motion: 3 m in 5 s (0.6 m/s) rules out noise while stopped.
MIN_MANEUVER_PATH_M = 3.0
#: Well past a lane change's few degrees and well short of a right angle, so 60–90° intersection turns qualify.
TURN_MIN_HEADING_RAD = math.radians(45.0)
#: Halfway between a right-angle turn and a full reversal.
U_TURN_MIN_HEADING_RAD = math.radians(135.0)
#: More than half of a 3.5–4 m lane: the vehicle has crossed the lane boundary.
LANE_CHANGE_MIN_SHIFT_M = 2.0
#: A speed change counts when |Δv| exceeds 2 m/s (0.4 m/s² sustained over 5 s) …
SPEED_CHANGE_MIN_ABS = 2.0
#: … and 10% of the initial speed, so highway speed-keeping fluctuations stay "cruise".
SPEED_CHANGE_MIN_REL = 0.1


def _wrap(angle: torch.Tensor) -> torch.Tensor:
    return torch.remainder(angle + math.pi, 2.0 * math.pi) - math.pi


def trajectory_features(positions: torch.Tensor, init_speed: torch.Tensor) -> dict[str, torch.Tensor]:
    """Geometry features used by :func:`label_intents`: each [N]. See the module docstring for definitions."""
    if positions.dim() != 3 or positions.shape[-1] != 2 or positions.shape[1] < 3:
        raise ValueError(f"positions must be [N, T>=3, 2], got {tuple(positions.shape)}")
    init_speed = init_speed.reshape(-1).to(positions.dtype)
    if init_speed.shape[0] != positions.shape[0]:
        raise ValueError(f"init_speed has {init_speed.shape[0]} entries for {positions.shape[0]} trajectories")
    if not torch.isfinite(positions).all() or not torch.isfinite(init_speed).all():
        raise ValueError("positions and init_speed must be finite")
    origin = positions.new_zeros(positions.shape[0], 1, 2)
    pts = torch.cat([origin, positions], dim=1)
    seg = pts[:, 1:] - pts[:, :-1]  # [N, T, 2]
    seg_len = seg.norm(dim=-1)
    path_length = seg_len.sum(-1)
    valid = seg_len >= MIN_SEGMENT_M
    raw_heading = torch.atan2(seg[..., 1], seg[..., 0])
    # Forward-fill headings of short segments with the last valid one (heading 0 before any valid segment).
    idx = torch.arange(seg.shape[1], device=positions.device).expand_as(seg_len)
    last_valid = torch.where(valid, idx, torch.full_like(idx, -1)).cummax(dim=1).values
    filled = torch.where(last_valid >= 0, raw_heading.gather(1, last_valid.clamp(min=0)), torch.zeros_like(raw_heading))
    prev = torch.cat([filled.new_zeros(filled.shape[0], 1), filled[:, :-1]], dim=1)
    heading_change = _wrap(filled - prev).sum(-1)
    # Endpoint of the constant-curvature arc of length L turning by Δψ (straight line when Δψ → 0).
    small = heading_change.abs() < 1e-4
    safe = torch.where(small, torch.ones_like(heading_change), heading_change)
    arc_x = torch.where(small, path_length, path_length * torch.sin(safe) / safe)
    arc_y = torch.where(small, path_length * heading_change / 2.0, path_length * (1 - torch.cos(safe)) / safe)
    end = positions[:, -1]
    normal = torch.stack([-torch.sin(heading_change), torch.cos(heading_change)], dim=-1)
    lateral_shift = (end[:, 0] - arc_x) * normal[:, 0] + (end[:, 1] - arc_y) * normal[:, 1]
    end_speed = (positions[:, -1] - positions[:, -3]).norm(dim=-1) / (2 * WAYPOINT_DT_S)
    return {
        "path_length": path_length,
        "heading_change": heading_change,
        "lateral_shift": lateral_shift,
        "speed_change": end_speed - init_speed,
        "end_speed": end_speed,
    }


def label_intents(positions: torch.Tensor, init_speed: torch.Tensor) -> torch.Tensor:
    """Rule-derived intent of each trajectory (DIAL §3.1).

    Args:
        positions: [N, 20, 2] future positions in the ego frame (metres, +x forward, +y left), origin excluded.
        init_speed: [N] (or [N, 1]) speed at t = 0 in m/s.

    Returns:
        LongTensor [N] of :class:`Intent` values in 0 … 7.
    """
    f = trajectory_features(positions, init_speed)
    return _labels(f, init_speed.reshape(-1).to(positions.dtype), 1.0)


def _labels(f: dict[str, torch.Tensor], v0: torch.Tensor, scale: float) -> torch.Tensor:
    """The rules of :func:`label_intents` on features ``f``, every threshold multiplied by ``scale``."""
    moving = f["path_length"] >= MIN_MANEUVER_PATH_M * scale
    dpsi, shift, dv = f["heading_change"], f["lateral_shift"], f["speed_change"]
    speed_threshold = torch.clamp(SPEED_CHANGE_MIN_REL * scale * v0, min=SPEED_CHANGE_MIN_ABS * scale)

    labels = torch.full(dpsi.shape, int(Intent.CRUISE), dtype=torch.long, device=dpsi.device)
    # Assign from the lowest priority up so that higher-priority rules overwrite.
    labels[dv <= -speed_threshold] = int(Intent.DECELERATE)
    labels[dv >= speed_threshold] = int(Intent.ACCELERATE)
    lane_change = moving & (shift.abs() >= LANE_CHANGE_MIN_SHIFT_M * scale)
    labels[lane_change & (shift > 0)] = int(Intent.LANE_CHANGE_LEFT)
    labels[lane_change & (shift < 0)] = int(Intent.LANE_CHANGE_RIGHT)
    turn = moving & (dpsi.abs() >= TURN_MIN_HEADING_RAD * scale)
    labels[turn & (dpsi > 0)] = int(Intent.TURN_LEFT)
    labels[turn & (dpsi < 0)] = int(Intent.TURN_RIGHT)
    labels[moving & (dpsi.abs() >= U_TURN_MIN_HEADING_RAD * scale)] = int(Intent.U_TURN)
    return labels


def ambiguous_labels(positions: torch.Tensor, init_speed: torch.Tensor, margin: float) -> torch.Tensor:
    """Which trajectories have a label near a rule boundary: [N] bool, True where :func:`label_intents` with every
    threshold scaled by (1 − ``margin``) or by (1 + ``margin``) gives another intent than with the thresholds as
    they are. A 1.9 m lane change (threshold 2 m) or a 130° turn (U-turn from 135°) is ambiguous at margin 0.1:
    the rule's choice there is arbitrary, and a demonstration labelled by it teaches the intent little.
    ``margin`` 0 marks nothing."""
    if not 0.0 <= margin < 1.0:
        raise ValueError(f"margin must be in [0, 1), got {margin}")
    f = trajectory_features(positions, init_speed)
    v0 = init_speed.reshape(-1).to(positions.dtype)
    nominal = _labels(f, v0, 1.0)
    if margin == 0.0:
        return torch.zeros_like(nominal, dtype=torch.bool)
    return (_labels(f, v0, 1.0 - margin) != nominal) | (_labels(f, v0, 1.0 + margin) != nominal)


#: The routing command each turning intent implies; the other intents imply none (a lane change, a speed change or
#: cruising happens on whatever route the navigator gives).
ROUTE_OF_INTENT: dict[int, int] = {
    int(Intent.TURN_LEFT): int(Route.GO_LEFT),
    int(Intent.U_TURN): int(Route.GO_LEFT),
    int(Intent.TURN_RIGHT): int(Route.GO_RIGHT),
}


def implied_route(intents: torch.Tensor, route: torch.Tensor) -> torch.Tensor:
    """The routing command a decode of ``intents`` would be consistent with: :data:`ROUTE_OF_INTENT` for the turning
    intents, ``route`` (same shape, or broadcastable) for every other intent and NULL.

    On the embedded benchmark the command is derived from the logged ego's own next 8 s, so a counterfactual turn
    usually contradicts it (GO_LEFT with a requested right turn); decoding with the implied command measures how
    much of a turn request the routing command overrides (``tools/adherence.py --route_from_intent``)."""
    out = torch.broadcast_to(route, intents.shape).clone()
    for intent, command in ROUTE_OF_INTENT.items():
        out = torch.where(intents == intent, torch.full_like(out, command), out)
    return out


def intent_histogram(labels: torch.Tensor) -> dict[str, float]:
    """Fraction of each intent name among ``labels`` (NULL excluded)."""
    labels = labels.reshape(-1)
    counts = torch.bincount(labels.clamp(0, NUM_INTENTS - 1), minlength=NUM_INTENTS).double()
    total = max(int(labels.numel()), 1)
    return {name: float(counts[i] / total) for i, name in enumerate(INTENT_NAMES)}


def rater_intents(rater_trajectories: torch.Tensor, init_speed: torch.Tensor) -> torch.Tensor:
    """:func:`label_intents` of every rater trajectory: [F, R, 20, 2] with init speeds [F] → [F, R]."""
    f, r = rater_trajectories.shape[:2]
    v = init_speed.reshape(-1).repeat_interleave(r)
    return label_intents(rater_trajectories.reshape(f * r, *rater_trajectories.shape[2:]), v).reshape(f, r)


def logged_and_top_rater_intents(
    action: torch.Tensor, rater_trajectories: torch.Tensor, rater_scores: torch.Tensor, init_speed: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-scene (logged, top-rater) intents [F]: :func:`label_intents` of the logged future ``action`` [F, 20, 2]
    and of the highest-scored rater trajectory (``rater_trajectories`` [F, R, 20, 2], ``rater_scores`` [F, R];
    padded raters score −1, so they are never the top). The scene intents of DIAL §4.4's ``gt`` and
    ``top_rater`` strategies."""
    v = init_speed.reshape(-1)
    top = rater_trajectories[torch.arange(rater_trajectories.shape[0]), rater_scores.argmax(-1)]
    return label_intents(action, v), label_intents(top, v)


#: P1's thresholds: another maneuver at least 2 m away at 5 s that raters score at least 2 points higher.
MIN_DISTANCE_M = 2.0
MIN_MARGIN = 2.0


def another_maneuver_preferred(
    rater_trajectories: torch.Tensor,
    rater_scores: torch.Tensor,
    logged: torch.Tensor,
    logged_score: torch.Tensor,
    logged_intent: torch.Tensor,
    *,
    init_speed: torch.Tensor,
    min_distance_m: float = MIN_DISTANCE_M,
    min_margin: float = MIN_MARGIN,
) -> torch.Tensor:
    """DIAL's premise P1 per frame → bool [N]: a rater of another maneuver than the logged one scores clearly
    higher than every reference of the logged maneuver — the logged trajectory itself (its standard RFS) and every
    rater with the logged intent — and ends at least ``min_distance_m`` from each at 5 s
    (:mod:`dial_trl.evaluation.premise` has the whole premise).

    Args: ``rater_trajectories`` [N, R, 20, 2] (ego frame), ``rater_scores`` [N, R] (−1: no rater), ``logged``
    [N, 20, 2], ``logged_score`` [N] (its standard RFS), ``logged_intent`` [N], ``init_speed`` [N] or [N, 1].
    """
    n, r = rater_scores.shape
    v0 = init_speed.reshape(n).float()
    intents = rater_intents(rater_trajectories.float(), v0)  # [N, R]
    logged_intent = logged_intent.reshape(n)
    real = rater_scores >= 0
    end = rater_trajectories[..., -1, :].float()  # [N, R, 2]
    # references of the logged maneuver: the logged trajectory plus the raters that share its intent
    ref_end = torch.cat([logged[:, None, -1, :].float(), end], 1)  # [N, 1 + R, 2]
    ref_score = torch.cat([logged_score.reshape(n, 1).float(), rater_scores.float()], 1)
    is_ref = torch.cat([torch.ones(n, 1, dtype=torch.bool), real & (intents == logged_intent[:, None])], 1)
    other = real & (intents != logged_intent[:, None])  # [N, R] candidates j
    dist = torch.linalg.vector_norm(end[:, :, None, :] - ref_end[:, None, :, :], dim=-1)  # [N, R, 1 + R]
    beats = (dist >= min_distance_m) & (rater_scores.float()[:, :, None] >= ref_score[:, None, :] + min_margin)
    beats_all = (beats | ~is_ref[:, None, :]).all(-1)  # [N, R]
    return (other & beats_all).any(-1)
