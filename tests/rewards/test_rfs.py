"""RFS: every probe and consequence of the metric as specified in docs/specs/rfs.md (WOD-E2E RFS and DIAL's
training variant), and parity with a plain reference written from that spec."""

import math

import numpy as np
import pytest
import torch

from dial_trl.rewards.rfs import (
    DENSE_ANCHORS_S,
    STANDARD_ANCHORS_S,
    pad_rater_trajectories,
    rater_feedback_score,
    shaped_rfs,
    speed_scale,
    summarize_rfs,
)

V = 10.0  # m/s: τ_lat = (0.948, 1.706), τ_lng = (3.792, 6.825) per the spec
S10 = 0.5 + 0.5 * (10 - 1.4) / (11 - 1.4)


def straight(speed=V, n=20):
    """Straight-ahead trajectory at constant speed, [n, 2]."""
    t = torch.arange(1, n + 1, dtype=torch.float64) * 0.25
    return torch.stack([speed * t, torch.zeros_like(t)], dim=-1)


def frame(raters, labels):
    """One frame of raters padded to 3 by repeating the last one."""
    raters = list(raters) + [raters[-1]] * (3 - len(raters))
    labels = list(labels) + [labels[-1]] * (3 - len(labels))
    return torch.stack(raters)[None], torch.tensor([labels], dtype=torch.float64)


def score_one(pred, raters, labels, v=V):
    r, y = frame(raters, labels)
    res = rater_feedback_score(pred[None], r, y, torch.tensor([v], dtype=torch.float64))
    return float(res.score[0]), bool(res.inside[0])


# ---------------------------------------------------------------- a plain reference, one frame at a time
def reference_rfs(pred, raters, labels, v):
    """Per-frame RFS written from the spec with Python loops (no vectorisation, no shared code)."""
    s = min(max(0.5 + 0.5 * (v - 1.4) / (11.0 - 1.4), 0.5), 1.0)
    anchors = [(11, 1.0), (19, 1.8)]
    per_anchor_best = []
    inside_per_rater = [True] * len(raters)
    for k, base in anchors:
        lat_t, lng_t = s * base, 4.0 * s * base
        best = -1.0
        for j, r in enumerate(raters):
            # direction of the step into waypoint k, zero steps reuse the previous direction
            direction = (1.0, 0.0)
            prev = (0.0, 0.0)
            for i in range(k + 1):
                step = (r[i][0] - prev[0], r[i][1] - prev[1])
                norm = math.hypot(*step)
                if norm > 0:
                    direction = (step[0] / norm, step[1] / norm)
                prev = (r[i][0], r[i][1])
            ex, ey = pred[k][0] - r[k][0], pred[k][1] - r[k][1]
            lng = abs(ex * direction[0] + ey * direction[1])
            lat = abs(-ex * direction[1] + ey * direction[0])
            d = max(lng / lng_t, lat / lat_t)
            if d > 1.0:
                inside_per_rater[j] = False
            best = max(best, labels[j] * 0.1 ** max(d - 1.0, 0.0))
        per_anchor_best.append(best)
    raw = sum(per_anchor_best) / 2
    inside = any(inside_per_rater)
    return (raw if inside else max(4.0, raw)), inside


# ---------------------------------------------------------------- spec probes and consequences
def test_speed_scale_matches_spec_thresholds_at_10_mps():
    s = float(speed_scale(torch.tensor(10.0, dtype=torch.float64)))
    assert s * 1.0 == pytest.approx(0.948, abs=5e-4)
    assert s * 1.8 == pytest.approx(1.706, abs=5e-4)
    assert 4 * s * 1.8 == pytest.approx(6.825, abs=5e-4)
    assert float(speed_scale(torch.tensor(0.0))) == 0.5 and float(speed_scale(torch.tensor(30.0))) == 1.0


def test_exact_match_keeps_label():
    assert score_one(straight(), [straight()], [7.0]) == (7.0, True)


def test_one_and_a_half_lateral_threshold_is_floored_to_four():
    pred = straight().clone()
    pred[11, 1] += 1.5 * S10 * 1.0
    pred[19, 1] += 1.5 * S10 * 1.8
    r, y = frame([straight()], [10.0])
    raw = shaped_rfs(
        pred[None],
        r,
        y,
        torch.tensor([V], dtype=torch.float64),
        aggregation="max",
        anchors_s=STANDARD_ANCHORS_S,
        floor=False,
    ).score
    assert float(raw) == pytest.approx(10 * 0.1**0.5, abs=1e-9)  # 3.162
    assert score_one(pred, [straight()], [10.0]) == (pytest.approx(4.0), False)


def test_inside_low_label_rater_scores_its_label_without_floor():
    assert score_one(straight(), [straight()], [2.0]) == (pytest.approx(2.0), True)


def test_far_from_every_rater_scores_four():
    far = straight() + torch.tensor([0.0, 30.0], dtype=torch.float64)
    assert score_one(far, [straight()], [10.0]) == (pytest.approx(4.0), False)


def test_mixed_raters_take_per_anchor_max_and_are_not_inside():
    a = straight()
    b = straight().clone()
    b[:, 1] = 5.0  # 5 m to the left of A everywhere
    pred = a.clone()
    pred[19] = b[19]  # matches A at 3 s, B at 5 s
    score, inside = score_one(pred, [a, b], [10.0, 8.0])
    assert score == pytest.approx(9.0) and inside is False


def test_ten_percent_slower_along_rater_is_inside_longitudinal_box():
    assert score_one(straight(0.9 * V), [straight()], [10.0]) == (pytest.approx(10.0), True)


def test_only_3s_and_5s_points_matter():
    pred = straight().clone()
    keep = torch.zeros(20, dtype=torch.bool)
    keep[[11, 19]] = True
    pred[~keep] += 50.0
    assert score_one(pred, [straight()], [9.0]) == (pytest.approx(9.0), True)


def test_threshold_boundary_is_inclusive():
    pred = straight().clone()
    pred[11, 1] += S10 * 1.0
    pred[19, 1] += S10 * 1.8
    score, inside = score_one(pred, [straight()], [6.0])
    assert inside and score == pytest.approx(6.0)


def test_zero_step_reuses_previous_direction():
    # Rater moves along +y (a left turn), then stops: the direction at the anchors stays +y.
    r = torch.zeros(20, 2, dtype=torch.float64)
    r[:8, 1] = torch.arange(1, 9, dtype=torch.float64)
    r[8:, 1] = 8.0
    pred = r.clone()
    pred[11, 1] += 3.0  # 3 m along the rater's direction (+y): longitudinal, inside 4·τ_lat
    pred[19, 1] += 3.0
    assert score_one(pred, [r], [10.0]) == (pytest.approx(10.0), True)
    pred2 = r.clone()
    pred2[11, 0] += 3.0  # 3 m across it: lateral, outside
    pred2[19, 0] += 3.0
    assert score_one(pred2, [r], [10.0])[1] is False


def test_zero_first_step_uses_plus_x():
    # A stationary rater: every step is zero, so direction (1, 0): x errors are longitudinal.
    r = torch.zeros(20, 2, dtype=torch.float64)
    pred = torch.zeros(20, 2, dtype=torch.float64)
    pred[:, 0] = 2.0  # 2 m forward, inside τ_lng ≥ 4·0.5·1.0 = 2.0 at v=0
    assert score_one(pred, [r], [8.0], v=0.0) == (pytest.approx(8.0), True)
    pred[:, 0] = 0.0
    pred[:, 1] = 0.6  # 0.6 m sideways > τ_lat = 0.5 at v = 0: outside
    assert score_one(pred, [r], [8.0], v=0.0)[1] is False


def test_short_raters_are_padded_with_last_point():
    short = straight()[:12]  # ends at 3 s
    padded = pad_rater_trajectories([[short.numpy()]], [[9.0]])
    assert padded.trajectories.shape == (1, 3, 20, 2)
    assert torch.allclose(padded.trajectories[0, 0, 12:], short[-1].float().expand(8, 2))
    # padded to 3 raters by repeating the last trajectory and label, with a mask marking the copies
    assert padded.scores.tolist() == [[9.0, 9.0, 9.0]]
    assert padded.mask.tolist() == [[True, False, False]]
    # The padded rater stands still after 3 s; a prediction that stops there scores its label.
    pred = padded.trajectories[0, 0].double()
    res = rater_feedback_score(
        pred[None], padded.trajectories.double(), padded.scores.double(), torch.tensor([V], dtype=torch.float64)
    )
    assert float(res.score) == pytest.approx(9.0)


def test_pad_cuts_long_lists_and_filters_unrated_with_counts():
    t = straight().numpy()
    long = np.concatenate([t, t[-1:] + 1.0])  # 21 points
    padded = pad_rater_trajectories(
        [[t, long, t, t], [t], [t], []],
        [[5.0, 6.0, 7.0, 8.0], [-1.0], [3.0], []],
    )
    assert padded.kept == [0, 2]
    assert padded.num_unrated_raters == 1 and padded.num_frames_without_raters == 2
    assert padded.scores.tolist() == [[5.0, 6.0, 7.0], [3.0, 3.0, 3.0]]
    assert torch.allclose(padded.trajectories[0, 1], torch.as_tensor(t, dtype=torch.float32))


def test_unrated_scores_are_rejected_by_the_scorer():
    r, y = frame([straight()], [10.0])
    y[0, 1] = -1.0
    with pytest.raises(ValueError, match="unrated"):
        rater_feedback_score(straight()[None], r, y, torch.tensor([V]))


@pytest.mark.parametrize("bad", ["nan", "score", "shape", "points"])
def test_bad_input_is_a_clear_error(bad):
    r, y = frame([straight()], [10.0])
    pred, v = straight()[None], torch.tensor([V], dtype=torch.float64)
    if bad == "nan":
        pred = pred.clone()
        pred[0, 3, 0] = float("nan")
    elif bad == "score":
        y = y + 1.5  # 11.5
    elif bad == "shape":
        pred = pred.expand(2, 20, 2)
    elif bad == "points":
        pred = pred[:, :10]
    with pytest.raises(ValueError):
        rater_feedback_score(pred, r, y, v)


def test_frame_weights_give_the_weighted_sum():
    r, y = frame([straight()], [10.0])
    preds = torch.stack([straight(), straight() + torch.tensor([0.0, 30.0], dtype=torch.float64)])[None]
    res = rater_feedback_score(
        preds,
        r,
        y,
        torch.tensor([V], dtype=torch.float64),
        frame_weights=torch.tensor([[0.25, 0.75]], dtype=torch.float64),
    )
    assert res.score.shape == (1, 2)
    assert float(res.frame_score[0]) == pytest.approx(0.25 * 10 + 0.75 * 4)


# ---------------------------------------------------------------- parity with the reference
def random_case(b, i, dtype, seed):
    g = torch.Generator().manual_seed(seed)
    v = torch.rand(b, generator=g, dtype=torch.float64) * 20
    heading = (torch.rand(b, 3, 1, generator=g, dtype=torch.float64) - 0.5) * 2.0
    speed = v[:, None, None] * (0.6 + 0.8 * torch.rand(b, 3, 1, generator=g, dtype=torch.float64))
    tt = torch.arange(1, 21, dtype=torch.float64) * 0.25
    curv = (torch.rand(b, 3, 1, generator=g, dtype=torch.float64) - 0.5) * 0.3
    ang = heading * 0 + curv * tt
    raters = torch.stack(
        [torch.cumsum(speed * 0.25 * torch.cos(ang), -1), torch.cumsum(speed * 0.25 * torch.sin(ang), -1)], dim=-1
    )
    raters[:, 2, 15:] = raters[:, 2, 14:15]  # a rater that stops: zero steps
    labels = torch.randint(0, 11, (b, 3), generator=g).double()
    base = raters[:, torch.randint(0, 3, (1,), generator=g).item()]
    preds = base[:, None] + torch.randn(b, i, 20, 2, generator=g, dtype=torch.float64) * 1.5
    return preds.to(dtype), raters.to(dtype), labels.to(dtype), v.to(dtype)


@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-9), (torch.float32, 1e-4)])
def test_random_parity_with_plain_reference(dtype, tol):
    preds, raters, labels, v = random_case(64, 4, dtype, seed=0)
    res = rater_feedback_score(preds, raters, labels, v)
    assert res.score.dtype == dtype and res.score.shape == (64, 4)
    n_inside = 0
    for b in range(64):
        for i in range(4):
            want, inside = reference_rfs(
                preds[b, i].double().tolist(), raters[b].double().tolist(), labels[b].double().tolist(), float(v[b])
            )
            assert abs(float(res.score[b, i]) - want) <= tol, (b, i)
            if dtype == torch.float64:
                assert bool(res.inside[b, i]) == inside
            n_inside += inside
    assert 0 < n_inside < 256  # the case exercises both branches


def test_grpo_layout_scores_each_group_against_its_own_raters():
    preds, raters, labels, v = random_case(8, 16, torch.float64, seed=1)
    grouped = rater_feedback_score(preds, raters, labels, v).score
    flat = rater_feedback_score(
        preds.reshape(-1, 20, 2),
        raters.repeat_interleave(16, 0),
        labels.repeat_interleave(16, 0),
        v.repeat_interleave(16),
    ).score
    assert torch.allclose(grouped.reshape(-1), flat, atol=1e-12)


# ---------------------------------------------------------------- shaped reward
def test_shaped_reduces_to_standard_with_max_and_sparse_anchors():
    preds, raters, labels, v = random_case(32, 8, torch.float64, seed=2)
    std = rater_feedback_score(preds, raters, labels, v)
    sh = shaped_rfs(preds, raters, labels, v, aggregation="max", anchors_s=STANDARD_ANCHORS_S, floor=True)
    assert torch.allclose(sh.score, std.score, atol=1e-12)
    assert torch.equal(sh.inside, std.inside)


def test_softmax_weights_follow_labels_only():
    # Prediction exactly on rater 0 (label 4), far from rater 1 (label 10): reward = w0 · 4 (no floor).
    a, b = straight(), straight() + torch.tensor([0.0, 30.0], dtype=torch.float64)
    r = torch.stack([a, b, b])[None]
    y = torch.tensor([[4.0, 10.0, 10.0]], dtype=torch.float64)
    mask = torch.tensor([[True, True, False]])
    tau = 0.3
    w0 = math.exp(tau * 4) / (math.exp(tau * 4) + math.exp(tau * 10))
    far_decay = 0.1 ** (30 / (S10 * 1.0) - 1)  # negligible
    got = shaped_rfs(
        a[None],
        r,
        y,
        torch.tensor([V], dtype=torch.float64),
        temperature=tau,
        anchors_s=STANDARD_ANCHORS_S,
        floor=False,
        rater_mask=mask,
    ).score
    assert float(got) == pytest.approx(w0 * 4 + (1 - w0) * 10 * far_decay, abs=1e-9)
    mean = shaped_rfs(
        a[None],
        r,
        y,
        torch.tensor([V], dtype=torch.float64),
        aggregation="mean",
        anchors_s=STANDARD_ANCHORS_S,
        floor=False,
        rater_mask=mask,
    ).score
    assert float(mean) == pytest.approx(2.0, abs=1e-9)


def test_dense_anchors_penalise_intermediate_drift_that_standard_ignores():
    pred = straight().clone()
    pred[3, 1] += 3.0  # 1 s anchor drifts 3 m sideways
    r, y = frame([straight()], [10.0])
    v = torch.tensor([V], dtype=torch.float64)
    assert float(rater_feedback_score(pred[None], r, y, v).score) == pytest.approx(10.0)
    dense = shaped_rfs(pred[None], r, y, v, aggregation="max", anchors_s=DENSE_ANCHORS_S, floor=False)
    lat_1s = S10 * 0.2  # interpolated base threshold at 1 s
    want = (10 * 0.1 ** (3.0 / lat_1s - 1) + 4 * 10) / 5
    assert float(dense.score) == pytest.approx(want, abs=1e-9)
    assert bool(dense.inside) is False


def test_shaped_rejects_unknown_aggregation():
    r, y = frame([straight()], [10.0])
    with pytest.raises(ValueError, match="aggregation"):
        shaped_rfs(straight()[None], r, y, torch.tensor([V]), aggregation="median")


def test_summary_frame_mean_trust_region_and_cluster_mean():
    score = torch.tensor([10.0, 4.0, 6.0, 8.0])
    inside = torch.tensor([True, False, True, False])
    out = summarize_rfs(score, inside, clusters=["a", "a", "a", "b"])
    assert out["rfs"] == pytest.approx(7.0)
    assert out["trust_region_rate"] == pytest.approx(50.0)
    assert out["rfs_cluster_mean"] == pytest.approx((20 / 3 + 8) / 2)


def test_inputs_off_the_wod_e2e_layout_are_refused_not_scored():
    """The RFS is defined on 20 waypoints at 4 Hz with speeds in m/s: a 10 Hz trajectory (T = 50) once scored a 3 m
    swerve 10.0, T = 10 failed with an index error, and km/h speeds were scored silently."""
    import pytest

    from dial_trl.rewards.rfs import rater_feedback_score

    def case(t: int, speed: float):
        pred = torch.zeros(1, t, 2)
        raters = torch.zeros(1, 3, t, 2)
        return pred, raters, torch.tensor([[9.0, 5.0, 1.0]]), torch.tensor([speed])

    for t in (10, 50):
        with pytest.raises(ValueError, match="20 waypoints"):
            rater_feedback_score(*case(t, 10.0))
    with pytest.raises(ValueError, match="m/s"):
        rater_feedback_score(*case(20, 90.0))  # 90 km/h given as the speed
    assert float(rater_feedback_score(*case(20, 25.0)).score) == 9.0  # on the layout: scored
