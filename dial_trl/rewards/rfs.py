"""The WOD-E2E Rater Feedback Score (RFS) and DIAL's training-side variant, vectorised in torch.

Standard RFS (the official ``rater_feedback_utils.py`` and Xu et al. 2025, WOD-E2E §3.5), per predicted trajectory
p against up to three rater trajectories r_j with labels y_j ∈ [0, 10], at the anchors a ∈ {3 s, 5 s}
(waypoint index 4·a − 1):

    s(v)      = clip(0.5 + 0.5·(v − 1.4)/(11 − 1.4), 0.5, 1)            speed scale from init_speed v
    τ_lat(a)  = s(v)·(1.0, 1.8)_a metres,  τ_lng(a) = 4·τ_lat(a)
    u_j(a)    = direction of the rater's step into waypoint a (origin prepended; a zero step reuses the previous
                direction, a zero first step uses (1, 0)); n_j = (−u_y, u_x)
    e         = p(a) − r_j(a),  d_j(a) = max(|e·u_j| / τ_lng(a), |e·n_j| / τ_lat(a))
    score_j(a)= y_j · 0.1^max(d_j(a) − 1, 0)
    RFS       = mean_a max_j score_j(a);  inside = ∃ j: d_j(a) ≤ 1 at every anchor;  if not inside: max(4, RFS)

DIAL's training reward (DIAL §3.3, eq. (4)) keeps the rater inputs and changes the aggregation:

    R̃_a = Σ_p softmax(τ·y)_p · y_p · 0.1^max(d_p(a) − 1, 0),     R̃ = mean_a R̃_a

with dense anchors {1, 2, 3, 4, 5} s. The paper does not give thresholds at 1, 2 and 4 s; ours interpolate the base
lateral threshold linearly in time through (3 s, 1.0 m) and (5 s, 1.8 m), i.e. τ_lat(t) = s(v)·(0.2 + 0.4·(t − 1))
— 0.2, 0.6, 1.0, 1.4, 1.8 m at 1 … 5 s — with τ_lng = 4·τ_lat as in the standard metric.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch

from dial_trl.keys import FUTURE_STEPS as NUM_WAYPOINTS
from dial_trl.keys import NUM_RATERS, WAYPOINT_HZ

STANDARD_ANCHORS_S: tuple[float, ...] = (3.0, 5.0)  # WOD-E2E
DENSE_ANCHORS_S: tuple[float, ...] = (1.0, 2.0, 3.0, 4.0, 5.0)  # DIAL §3.3
LATERAL_BASE_M = {3.0: 1.0, 5.0: 1.8}  # WOD-E2E thresholds at the two anchors
LONGITUDINAL_MULTIPLIER = 4.0
LATERAL_MULTIPLIER = 1.0
DECAY = 0.1
FLOOR = 4.0
MAX_SCORE = 10.0
MAX_SPEED_MPS = 70.0  # a plausibility bound on init_speed (252 km/h): larger values are not m/s
UNRATED_SCORE = -1.0  # WOD-E2E marks invalid / unrated trajectories with −1
MAIN_TEMPERATURE = 0.3  # DIAL §3.3 / §4.5 main configuration


@dataclass
class RFSResult:
    """``score`` and ``inside`` have the predictions' leading shape ([B] or [B, I]).

    ``frame_score`` [B] is the official weighted sum over I when frame weights were given, else ``None``.
    """

    score: torch.Tensor
    inside: torch.Tensor
    frame_score: torch.Tensor | None = None


def speed_scale(init_speed: torch.Tensor) -> torch.Tensor:
    """s(v) = clip(0.5 + 0.5·(v − 1.4)/(11 − 1.4), 0.5, 1.0)."""
    return torch.clamp(0.5 + 0.5 * (init_speed - 1.4) / (11.0 - 1.4), 0.5, 1.0)


def base_lateral_threshold(anchor_s: float) -> float:
    """Base lateral threshold (metres, before the speed scale) at ``anchor_s`` seconds.

    The official values at 3 s and 5 s; elsewhere the straight line through them (our choice, see module doc).
    """
    if anchor_s in LATERAL_BASE_M:
        return LATERAL_BASE_M[anchor_s]
    return 1.0 + (1.8 - 1.0) * (anchor_s - 3.0) / (5.0 - 3.0)


def anchor_index(anchor_s: float, hz: float = WAYPOINT_HZ) -> int:
    """Waypoint index of an anchor: seconds·4 − 1 (the origin is not a waypoint)."""
    idx = anchor_s * hz - 1
    if abs(idx - round(idx)) > 1e-9 or round(idx) < 0:
        raise ValueError(f"anchor {anchor_s} s is not on the {hz} Hz waypoint grid")
    return int(round(idx))


def rater_directions(rater_trajectories: torch.Tensor) -> torch.Tensor:
    """Unit step directions into every waypoint, [..., T, 2], with the zero-step rules of the official metric."""
    origin = torch.zeros_like(rater_trajectories[..., :1, :])
    steps = rater_trajectories - torch.cat([origin, rater_trajectories[..., :-1, :]], dim=-2)
    norm = torch.linalg.vector_norm(steps, dim=-1)
    nonzero = norm > 0
    t = steps.shape[-2]
    idx = torch.arange(t, device=steps.device).expand(norm.shape)
    last = torch.where(nonzero, idx, torch.full_like(idx, -1)).cummax(dim=-1).values
    unit = steps / torch.where(nonzero, norm, torch.ones_like(norm)).unsqueeze(-1)
    gathered = unit.gather(-2, last.clamp(min=0).unsqueeze(-1).expand(*last.shape, 2))
    default = torch.zeros_like(gathered)
    default[..., 0] = 1.0
    return torch.where((last >= 0).unsqueeze(-1), gathered, default)


def _validate(
    predictions: torch.Tensor, rater_trajectories: torch.Tensor, rater_scores: torch.Tensor, init_speed: torch.Tensor
) -> tuple[torch.Tensor, bool]:
    if predictions.dim() not in (3, 4) or predictions.shape[-1] != 2:
        raise ValueError(f"predictions must be [B, T, 2] or [B, I, T, 2], got {tuple(predictions.shape)}")
    single = predictions.dim() == 3
    preds = predictions.unsqueeze(1) if single else predictions
    b, _, t, _ = preds.shape
    if t != NUM_WAYPOINTS:
        raise ValueError(
            f"the RFS is defined on {NUM_WAYPOINTS} waypoints at {WAYPOINT_HZ:g} Hz (0.25 … 5 s), got T = {t}: "
            "resample the trajectories to 4 Hz"
        )
    if rater_trajectories.dim() != 4 or rater_trajectories.shape[0] != b or rater_trajectories.shape[-1] != 2:
        raise ValueError(f"rater_trajectories must be [B={b}, R, T, 2], got {tuple(rater_trajectories.shape)}")
    if rater_trajectories.shape[2] != t:
        raise ValueError(
            f"rater trajectories have {rater_trajectories.shape[2]} points, predictions {t}; "
            "pad them with pad_rater_trajectories"
        )
    if tuple(rater_scores.shape) != tuple(rater_trajectories.shape[:2]):
        raise ValueError(
            f"rater_scores must be [B, R]={tuple(rater_trajectories.shape[:2])}, got {tuple(rater_scores.shape)}"
        )
    if tuple(init_speed.reshape(-1).shape) != (b,):
        raise ValueError(f"init_speed must have B={b} entries, got shape {tuple(init_speed.shape)}")
    for name, x in (
        ("predictions", preds),
        ("rater_trajectories", rater_trajectories),
        ("rater_scores", rater_scores),
        ("init_speed", init_speed),
    ):
        if not torch.isfinite(x).all():
            raise ValueError(f"{name} contains NaN or inf")
    if (init_speed.abs() > MAX_SPEED_MPS).any():
        raise ValueError(
            f"init_speed up to {float(init_speed.abs().max()):.1f}: speeds are in m/s (over {MAX_SPEED_MPS:g} m/s "
            "is no car's; km/h divided by 3.6 gives m/s)"
        )
    if (rater_scores == UNRATED_SCORE).any():
        raise ValueError(
            "rater_scores contain -1 (unrated rater trajectories): filter them with "
            "pad_rater_trajectories before scoring"
        )
    if (rater_scores < 0).any() or (rater_scores > MAX_SCORE).any():
        raise ValueError("rater_scores must lie in [0, 10]")
    return preds, single


def anchor_distances(
    predictions: torch.Tensor,
    rater_trajectories: torch.Tensor,
    init_speed: torch.Tensor,
    anchors_s: Sequence[float] = STANDARD_ANCHORS_S,
) -> torch.Tensor:
    """Normalised box distances d_j(a), [B, I, R, A], for predictions [B, I, T, 2] and raters [B, R, T, 2].

    Raters are broadcast against the I predictions of their frame (no copy), which is the GRPO layout
    [G, K, T, 2] vs [G, 3, T, 2].
    """
    idx = torch.tensor([anchor_index(a) for a in anchors_s], device=predictions.device)
    dirs = rater_directions(rater_trajectories)[:, :, idx]  # [B, R, A, 2]
    rater_at = rater_trajectories[:, :, idx]  # [B, R, A, 2]
    pred_at = predictions[:, :, idx]  # [B, I, A, 2]
    base = torch.tensor(
        [base_lateral_threshold(a) for a in anchors_s], dtype=predictions.dtype, device=predictions.device
    )
    tau_lat = LATERAL_MULTIPLIER * speed_scale(init_speed.reshape(-1, 1).to(predictions.dtype)) * base  # [B, A]
    tau_lng = LONGITUDINAL_MULTIPLIER * tau_lat
    err = pred_at.unsqueeze(2) - rater_at.unsqueeze(1)  # [B, I, R, A, 2]
    u = dirs.unsqueeze(1)
    d_lng = (err[..., 0] * u[..., 0] + err[..., 1] * u[..., 1]).abs()
    d_lat = (-err[..., 0] * u[..., 1] + err[..., 1] * u[..., 0]).abs()
    return torch.maximum(d_lng / tau_lng[:, None, None, :], d_lat / tau_lat[:, None, None, :])


def _decay(d: torch.Tensor) -> torch.Tensor:
    return torch.pow(torch.as_tensor(DECAY, dtype=d.dtype, device=d.device), torch.clamp(d - 1.0, min=0.0))


def rater_feedback_score(
    predictions: torch.Tensor,
    rater_trajectories: torch.Tensor,
    rater_scores: torch.Tensor,
    init_speed: torch.Tensor,
    frame_weights: torch.Tensor | None = None,
) -> RFSResult:
    """Standard WOD-E2E RFS (see module doc), exactly as the leaderboard computes it.

    Args:
        predictions: [B, T, 2] or [B, I, T, 2] trajectories (metres, ego frame, 4 Hz, origin excluded).
        rater_trajectories: [B, 3, T, 2], padded as :func:`pad_rater_trajectories` does.
        rater_scores: [B, 3] labels in [0, 10]; −1 (unrated) is an error.
        init_speed: [B] (or [B, 1]) ego speed at t = 0 in m/s.
        frame_weights: optional [B, I]: ``frame_score`` = Σ_i w_i · score_i (the official, un-normalised sum).

    Returns:
        :class:`RFSResult` with ``score`` and ``inside`` shaped [B] or [B, I].

    Example:
        >>> raters = torch.zeros(1, 3, 20, 2); raters[..., 0] = torch.arange(1, 21) * 2.5
        >>> rater_feedback_score(raters[:, 0], raters, torch.full((1, 3), 9.0), torch.tensor([10.0])).score
        tensor([9.])
    """
    preds, single = _validate(predictions, rater_trajectories, rater_scores, init_speed)
    rater_scores = rater_scores.to(preds.dtype)
    d = anchor_distances(preds, rater_trajectories.to(preds.dtype), init_speed, STANDARD_ANCHORS_S)
    per_rater = rater_scores[:, None, :, None] * _decay(d)  # [B, I, R, A]
    raw = per_rater.amax(dim=2).mean(dim=-1)  # [B, I]
    inside = (d <= 1.0).all(dim=-1).any(dim=-1)  # [B, I]
    score = torch.where(inside, raw, torch.clamp(raw, min=FLOOR))
    frame_score = None
    if frame_weights is not None:
        w = frame_weights.to(score.dtype)
        w = w.unsqueeze(1) if single and w.dim() == 1 else w
        if tuple(w.shape) != tuple(score.shape):
            raise ValueError(f"frame_weights must be {tuple(score.shape)}, got {tuple(frame_weights.shape)}")
        frame_score = (w * score).sum(-1)
    if single:
        score, inside = score.squeeze(1), inside.squeeze(1)
    return RFSResult(score=score, inside=inside, frame_score=frame_score)


Aggregation = Literal["max", "softmax", "mean"]


def shaped_rfs(
    predictions: torch.Tensor,
    rater_trajectories: torch.Tensor,
    rater_scores: torch.Tensor,
    init_speed: torch.Tensor,
    *,
    aggregation: Aggregation = "softmax",
    temperature: float = MAIN_TEMPERATURE,
    anchors_s: Sequence[float] = DENSE_ANCHORS_S,
    floor: bool = True,
    rater_mask: torch.Tensor | None = None,
) -> RFSResult:
    """DIAL's training-side RFS (DIAL §3.3, eq. (4)); evaluation always uses :func:`rater_feedback_score`.

    Args:
        aggregation: ``"max"`` (the evaluator's rater max, ablation rows A/B), ``"softmax"`` (label-softmax with
            temperature ``temperature``, rows C/D and the main τ = 0.3) or ``"mean"`` (uniform weights, τ → 0).
        anchors_s: anchor times in seconds: (3, 5) sparse as the evaluator, (1, 2, 3, 4, 5) dense (DIAL main).
        floor: apply max(4, ·) outside every trust region ("inside" = one rater within its box at every anchor
            in ``anchors_s``). The paper leaves this unstated; on by default, like the evaluator.
        rater_mask: optional [B, R] bool, False for padding raters. Padding repeats the last rater, which the max
            ignores but which would double its weight in softmax/mean; pass the mask from
            :func:`pad_rater_trajectories` to weight each real rater once.

    With ``aggregation="max"``, ``anchors_s=(3, 5)`` and ``floor=True`` this is exactly the standard RFS.
    Row A: max/sparse; B: max/dense; C: softmax τ=1/sparse; D: softmax τ=1/dense; main: softmax τ=0.3/dense.
    """
    preds, single = _validate(predictions, rater_trajectories, rater_scores, init_speed)
    y = rater_scores.to(preds.dtype)
    d = anchor_distances(preds, rater_trajectories.to(preds.dtype), init_speed, anchors_s)
    per_rater = y[:, None, :, None] * _decay(d)  # [B, I, R, A]
    mask = torch.ones_like(y, dtype=torch.bool) if rater_mask is None else rater_mask.to(torch.bool)
    if tuple(mask.shape) != tuple(y.shape) or not mask.any(dim=-1).all():
        raise ValueError("rater_mask must be [B, R] with at least one real rater per frame")
    if aggregation == "max":
        masked = torch.where(mask[:, None, :, None], per_rater, torch.full_like(per_rater, -1.0))
        per_anchor = masked.amax(dim=2)
    elif aggregation in ("softmax", "mean"):
        logits = temperature * y if aggregation == "softmax" else torch.zeros_like(y)
        logits = torch.where(mask, logits, torch.full_like(logits, -torch.inf))
        weights = torch.softmax(logits, dim=-1)  # depends on labels only, never on the prediction
        per_anchor = (weights[:, None, :, None] * per_rater).sum(dim=2)
    else:
        raise ValueError(f"aggregation must be 'max', 'softmax' or 'mean', got {aggregation!r}")
    raw = per_anchor.mean(dim=-1)
    inside = ((d <= 1.0).all(dim=-1) & mask[:, None, :]).any(dim=-1)
    score = torch.where(inside, raw, torch.clamp(raw, min=FLOOR)) if floor else raw
    if single:
        score, inside = score.squeeze(1), inside.squeeze(1)
    return RFSResult(score=score, inside=inside)


@dataclass
class PaddedRaters:
    """Output of :func:`pad_rater_trajectories`.

    ``trajectories`` [F, 3, 20, 2] and ``scores`` [F, 3] for the F kept frames; ``mask`` [F, 3] is False on
    padding raters; ``kept`` lists the input index of every kept frame; the counts say what was filtered.
    """

    trajectories: torch.Tensor
    scores: torch.Tensor
    mask: torch.Tensor
    kept: list[int]
    num_unrated_raters: int
    num_frames_without_raters: int


def pad_rater_trajectories(
    trajectories: Sequence[Sequence[np.ndarray | torch.Tensor | Sequence]],
    scores: Sequence[Sequence[float]],
    num_raters: int = NUM_RATERS,
    num_points: int = NUM_WAYPOINTS,
    dtype: torch.dtype = torch.float32,
) -> PaddedRaters:
    """Pad ragged per-frame rater lists to fixed tensors, as the official metric pads.

    Per frame: rater trajectories whose score is −1 (or missing / non-finite), or that have no points, are
    dropped and counted; frames left with none are dropped and counted. The remaining list is padded to
    ``num_raters`` by repeating the last trajectory and its label (or cut to the first ``num_raters``), and each
    trajectory is padded to ``num_points`` by repeating its last point (or cut).
    """
    if len(trajectories) != len(scores):
        raise ValueError(f"{len(trajectories)} frames of trajectories but {len(scores)} of scores")
    out_t, out_s, out_m, kept = [], [], [], []
    unrated = missing = 0
    for f, (trajs, labels) in enumerate(zip(trajectories, scores, strict=True)):
        if len(trajs) != len(labels):
            raise ValueError(f"frame {f}: {len(trajs)} rater trajectories but {len(labels)} scores")
        valid = []
        for traj, label in zip(trajs, labels, strict=True):
            arr = torch.as_tensor(np.asarray(traj, dtype=np.float64)).reshape(-1, 2)
            if label is None or not np.isfinite(label) or label < 0 or arr.shape[0] == 0:
                unrated += 1
                continue
            if label > MAX_SCORE:
                raise ValueError(f"frame {f}: rater score {label} is above 10")
            if not torch.isfinite(arr).all():
                raise ValueError(f"frame {f}: rater trajectory has NaN or inf")
            if arr.shape[0] < num_points:
                arr = torch.cat([arr, arr[-1:].expand(num_points - arr.shape[0], 2)], dim=0)
            valid.append((arr[:num_points], float(label)))
        if not valid:
            missing += 1
            continue
        mask = [True] * min(len(valid), num_raters) + [False] * max(num_raters - len(valid), 0)
        valid = valid[:num_raters] + [valid[-1]] * max(num_raters - len(valid), 0)
        out_t.append(torch.stack([v[0] for v in valid]))
        out_s.append(torch.tensor([v[1] for v in valid], dtype=torch.float64))
        out_m.append(torch.tensor(mask))
        kept.append(f)
    if out_t:
        traj_t, score_t, mask_t = torch.stack(out_t).to(dtype), torch.stack(out_s).to(dtype), torch.stack(out_m)
    else:
        traj_t = torch.zeros(0, num_raters, num_points, 2, dtype=dtype)
        score_t, mask_t = torch.zeros(0, num_raters, dtype=dtype), torch.zeros(0, num_raters, dtype=torch.bool)
    return PaddedRaters(traj_t, score_t, mask_t, kept, unrated, missing)


def summarize_rfs(score: torch.Tensor, inside: torch.Tensor, clusters: Sequence[str] | None = None) -> dict[str, float]:
    """Dataset-level figures over frames: ``rfs`` (frame mean), ``trust_region_rate`` (% of frames inside) and,
    when a scenario cluster per frame is given, ``rfs_cluster_mean`` (mean over clusters of their frame mean, as
    the official leaderboard averages)."""
    score, inside = score.reshape(-1).double(), inside.reshape(-1)
    if score.numel() == 0:
        raise ValueError("no frames to summarise")
    out = {"rfs": float(score.mean()), "trust_region_rate": 100.0 * float(inside.double().mean())}
    if clusters is not None:
        if len(clusters) != score.numel():
            raise ValueError(f"{len(clusters)} clusters for {score.numel()} frames")
        names = sorted(set(clusters))
        means = [float(score[torch.tensor([c == n for c in clusters])].mean()) for n in names]
        out["rfs_cluster_mean"] = float(np.mean(means))
    return out


#: DIAL Table 4 (§4.5) training-reward variants: name → (aggregation, temperature, anchors).
REWARD_VARIANTS: dict[str, tuple[str, float, tuple[float, ...]]] = {
    "main": ("softmax", 0.3, DENSE_ANCHORS_S),  # softmax + dense, τ = 0.3 (DIAL main)
    "A": ("max", 0.0, STANDARD_ANCHORS_S),  # vanilla: the evaluator as reward
    "B": ("max", 0.0, DENSE_ANCHORS_S),  # dense anchors only
    "C": ("softmax", 1.0, STANDARD_ANCHORS_S),  # softmax only
    "D": ("softmax", 1.0, DENSE_ANCHORS_S),  # softmax + dense (deployment-friendly)
    "tau0.5": ("softmax", 0.5, DENSE_ANCHORS_S),
    "mean": ("mean", 0.0, DENSE_ANCHORS_S),  # τ → 0 + dense
}


def make_reward_fn(variant: str = "main", floor: bool = True) -> Callable[..., torch.Tensor]:
    """A reward function ``(pred, raters, labels, init_speed, rater_mask=None) → [B, I]`` for a DIAL Table 4
    variant. ``rater_mask`` [B, R] (False on padding raters) makes softmax/mean weight each real rater once."""
    if variant not in REWARD_VARIANTS:
        raise ValueError(f"reward variant must be one of {sorted(REWARD_VARIANTS)}, got {variant!r}")
    aggregation, tau, anchors = REWARD_VARIANTS[variant]

    def reward(
        pred: torch.Tensor,
        raters: torch.Tensor,
        labels: torch.Tensor,
        v: torch.Tensor,
        rater_mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        return shaped_rfs(
            pred,
            raters,
            labels,
            v,
            aggregation=aggregation,
            temperature=tau,
            anchors_s=anchors,
            floor=floor,  # type: ignore[arg-type]
            rater_mask=rater_mask,
        ).score

    return reward
