"""Intent adherence on hand-built frames with a stub decoder whose trajectories are known."""

import math

import pytest
import torch
from tensordict import TensorDict

from dial_trl import keys
from dial_trl.evaluation.adherence import adherence_metrics, feasible_intents, intent_adherence, plot_confusion
from dial_trl.intents import INTENT_NAMES, NUM_INTENTS, Intent, label_intents

T = torch.arange(1, 21, dtype=torch.float32) * 0.25


def cruise(v=10.0):
    return torch.stack([v * T, torch.zeros_like(T)], -1)


def lane_change(shift, v=10.0):
    s = torch.clamp(T / 4.0, max=1.0)
    return torch.stack([v * T, shift * (10 * s**3 - 15 * s**4 + 6 * s**5)], -1)


C, L, R = cruise(), lane_change(3.5), lane_change(-3.5)


def test_the_prototypes_are_what_the_test_says():
    labels = label_intents(torch.stack([C, L, R]), torch.full((3,), 10.0))
    assert labels.tolist() == [Intent.CRUISE, Intent.LANE_CHANGE_LEFT, Intent.LANE_CHANGE_RIGHT]


def pool():
    """Frame 0: raters cruise / left / right, logged cruise. Frame 1: cruise, cruise, left; logged left.
    Frame 2: cruise, right and a *padded* left rater (score −1, masked): logged cruise."""
    raters = torch.stack([torch.stack([C, L, R]), torch.stack([C, C, L]), torch.stack([C, R, L])])
    return TensorDict(
        {
            keys.RATER_TRAJECTORIES: raters,
            keys.RATER_SCORES: torch.tensor([[10.0, 8.0, 5.0], [10.0, 9.0, 6.0], [10.0, 7.0, -1.0]]),
            keys.RATER_MASK: torch.tensor([[True, True, True], [True, True, True], [True, True, False]]),
            keys.INIT_SPEED: torch.full((3, 1), 10.0),
            keys.INTENT: torch.tensor([[Intent.CRUISE], [Intent.LANE_CHANGE_LEFT], [Intent.CRUISE]]),
        },
        batch_size=[3],
    )


def stub(calls):
    """Realises cruise and lane-change-left; everything else (right lane change included) comes out as cruise."""

    def decode(p, intents, w):
        calls.append(w)
        out = C.expand(*intents.shape, 20, 2).clone()
        out[intents == Intent.LANE_CHANGE_LEFT] = L
        return out

    return decode


def test_feasible_intents_are_rater_intents_plus_the_logged_one_without_padding():
    f = feasible_intents(pool())
    want = torch.zeros(3, NUM_INTENTS, dtype=torch.bool)
    want[0, [Intent.CRUISE, Intent.LANE_CHANGE_LEFT, Intent.LANE_CHANGE_RIGHT]] = True
    want[1, [Intent.CRUISE, Intent.LANE_CHANGE_LEFT]] = True
    want[2, [Intent.CRUISE, Intent.LANE_CHANGE_RIGHT]] = True  # the masked left rater does not count
    assert torch.equal(f, want)


def test_adherence_fractions_and_confusion_by_hand():
    calls = []
    res = intent_adherence(None, pool(), cfg_weights=(1.0, 3.0), decode=stub(calls))
    assert calls == [1.0, 3.0] and set(res) == {1.0, 3.0}
    a = res[3.0]
    # feasible pairs: f0 {C ✓, L ✓, R ✗}, f1 {C ✓, L ✓}, f2 {C ✓, R ✗}
    assert a.overall == pytest.approx(5 / 7) and a.counts == {"overall": 7, "logged": 3, "non_logged": 4}
    assert a.logged == 1.0  # C, L, C all realised
    assert a.non_logged == pytest.approx(2 / 4)  # f0 L ✓ R ✗, f1 C ✓, f2 R ✗
    per = a.per_intent
    assert per["cruise"] == 1.0 and per["lane_change_left"] == 1.0 and per["lane_change_right"] == 0.0
    assert all(math.isnan(per[n]) for n in INTENT_NAMES[3:])
    want = torch.zeros(NUM_INTENTS, NUM_INTENTS, dtype=torch.long)
    want[:, Intent.CRUISE] = 3
    want[Intent.LANE_CHANGE_LEFT] = 0
    want[Intent.LANE_CHANGE_LEFT, Intent.LANE_CHANGE_LEFT] = 3
    assert torch.equal(a.confusion, want)
    m = adherence_metrics(res)
    assert m["adherence/w3/non_logged"] == 0.5 and m["adherence/w1/overall"] == pytest.approx(5 / 7)


def test_feasible_only_decodes_give_the_same_fractions_and_decode_nothing_else():
    asked = []

    def decode(p, intents, w):
        asked.append(intents.clone())
        return stub([])(p, intents, w)

    every = intent_adherence(None, pool(), cfg_weights=(1.5,), decode=stub([]))[1.5]
    only = intent_adherence(None, pool(), cfg_weights=(1.5,), decode=decode, all_intents=False)[1.5]
    a, b = only.metrics(), every.metrics()
    assert a.keys() == b.keys() and only.counts == every.counts
    assert all(a[k] == b[k] or (math.isnan(a[k]) and math.isnan(b[k])) for k in a)
    # f0 has 3 feasible intents, f1 and f2 two each: [3, 3] requests, the short rows padded with their first one
    (req,) = asked
    assert req.shape == (3, 3)
    assert [sorted(set(r.tolist())) for r in req] == [
        [Intent.CRUISE, Intent.LANE_CHANGE_LEFT, Intent.LANE_CHANGE_RIGHT],
        [Intent.CRUISE, Intent.LANE_CHANGE_LEFT],
        [Intent.CRUISE, Intent.LANE_CHANGE_RIGHT],
    ]
    # the confusion matrix counts the 7 feasible requests only (all-intent: 3 frames x 8)
    assert int(only.confusion.sum()) == 7 and int(every.confusion.sum()) == 24
    assert int(only.confusion[Intent.LANE_CHANGE_RIGHT, Intent.CRUISE]) == 2  # both right requests came out cruise


def test_a_real_policy_decodes_every_intent_and_the_figure_renders(tmp_path):
    from dial_trl.policy.model import FlowPolicy
    from dial_trl.policy.normalizer import Normalizer

    torch.manual_seed(0)
    policy = FlowPolicy(
        Normalizer.identity(), image_keys=(), dim=16, encoder_depth=1, head_depth=1, heads=2, conditioning="additive"
    )
    p = pool()
    p[keys.STATE] = torch.zeros(3, keys.PAST_STEPS, keys.STATE_DIM)
    p[keys.ROUTE] = torch.ones(3, 1, dtype=torch.long)
    res = intent_adherence(policy, p, cfg_weights=(1.5,), num_steps=2)
    assert int(res[1.5].confusion.sum()) == 3 * NUM_INTENTS
    plot_confusion({"tiny": res[1.5]}, str(tmp_path / "c.png"))
    assert (tmp_path / "c.png").stat().st_size > 1000


def test_adherence_under_the_intent_adaptive_weight_by_hand():
    """The stub realises right lane changes only when decoded with a weight of at least 2: at the fixed weight
    1.5 none is realised; under w + α·(max p − p_c) with α = 1 the classifier gives each right request a gap
    that decides it (hand-computed weights)."""
    seen = []

    def decode(p, intents, w):
        seen.append(w.clone())
        out = stub([])(p, intents, w)
        out[(intents == Intent.LANE_CHANGE_RIGHT) & (w >= 2.0)] = R
        return out

    # classifier probabilities per frame (softmax of the log-probabilities): frame 0 sure of cruise (0.9, right
    # 0.0 → gap 0.9, w = 2.4), frame 2 unsure (cruise 0.5, right 0.4 → gap 0.1, w = 1.6)
    probs = torch.full((3, NUM_INTENTS), 1e-12)
    probs[0, Intent.CRUISE], probs[0, Intent.LANE_CHANGE_LEFT] = 0.9, 0.1
    probs[1, Intent.LANE_CHANGE_LEFT], probs[1, Intent.CRUISE] = 0.7, 0.3
    probs[2, Intent.CRUISE], probs[2, Intent.LANE_CHANGE_RIGHT], probs[2, Intent.LANE_CHANGE_LEFT] = 0.5, 0.4, 0.1
    logits = probs.log()
    fixed = intent_adherence(None, pool(), cfg_weights=(1.5,), decode=stub([]), all_intents=False)[1.5]
    res = intent_adherence(
        None, pool(), cfg_weights=(1.5,), decode=decode, all_intents=False, cfg_slope=1.0, logits=logits
    )
    a = res[1.5]
    (w,) = seen
    p = logits.softmax(-1)
    # every request's weight: 1.5 + (max p − p_c), by the feasible-first request layout checked above
    asked = torch.argsort((~feasible_intents(pool())).to(torch.int8), dim=-1, stable=True)[:, :3]
    asked = torch.where(torch.gather(feasible_intents(pool()), 1, asked), asked, asked[:, :1])
    for f in range(3):
        for k in range(3):
            c = int(asked[f, k])
            assert float(w[f, k]) == pytest.approx(1.5 + float(p[f].max() - p[f, c]), abs=1e-6)
    # the right request of frame 0 (w ≈ 2.4) is realised, frame 2's (w ≈ 1.6) is not; the rest as before
    assert fixed.non_logged == pytest.approx(2 / 4) and a.non_logged == pytest.approx(3 / 4)
    assert a.logged == 1.0 and a.cfg_slope == 1.0 and a.cfg_weight == 1.5
    m = a.metrics()
    assert m["adherence-a1/w1.5/non_logged"] == pytest.approx(0.75) and not any(k.startswith("adherence/") for k in m)
    back = type(a).from_state(a.to_state())
    assert back.cfg_slope == 1.0 and back.metrics() == m


def test_the_adaptive_weight_needs_logits_or_a_policy():
    with pytest.raises(ValueError, match="logits"):
        intent_adherence(None, pool(), cfg_weights=(1.5,), decode=stub([]), cfg_slope=1.0)
    with pytest.raises(ValueError, match="slope"):
        intent_adherence(None, pool(), cfg_weights=(1.5,), decode=stub([]), cfg_slope=-1.0)


def test_route_from_intent_decodes_turns_under_their_own_routing_command():
    """Each request is decoded as a plain ODE decode of the same scene whose routing command is the one its intent
    implies (by hand: GO_LEFT for turn left / U-turn, GO_RIGHT for turn right, the frame's own otherwise)."""
    from dial_trl.evaluation.adherence import route_from_intent_decoder
    from dial_trl.intents import Route
    from dial_trl.policy.deployment import ode_decode
    from dial_trl.policy.model import FlowPolicy
    from dial_trl.policy.normalizer import Normalizer

    torch.manual_seed(0)
    policy = FlowPolicy(
        Normalizer.identity(), image_keys=(), dim=16, encoder_depth=1, head_depth=1, heads=2, conditioning="additive"
    )
    with torch.no_grad():
        policy.encoder.route.weight.mul_(50.0)  # a routing command that moves the decode visibly
    p = pool()
    p[keys.STATE] = torch.randn(3, keys.PAST_STEPS, keys.STATE_DIM)
    p[keys.ROUTE] = torch.tensor([[Route.GO_STRAIGHT], [Route.GO_LEFT], [Route.GO_RIGHT]])
    requested = torch.tensor([[Intent.CRUISE, Intent.TURN_RIGHT, Intent.U_TURN]] * 3)
    got = route_from_intent_decoder(policy, num_steps=2)(p, requested, 1.5)
    assert got.shape == (3, 3, 20, 2)
    routes = {int(Intent.CRUISE): None, int(Intent.TURN_RIGHT): Route.GO_RIGHT, int(Intent.U_TURN): Route.GO_LEFT}
    for f in range(3):
        for j, c in enumerate(requested[f].tolist()):
            one = p[f : f + 1].clone()
            if routes[c] is not None:
                one[keys.ROUTE] = torch.tensor([[routes[c]]])
            want = ode_decode(policy, one, torch.tensor([[c]]), cfg_weight=1.5, num_steps=2)[0, 0]
            assert torch.allclose(got[f, j], want, atol=1e-5), (f, c)
    # the command matters here, so the test can tell: frame 0's right turn under its own GO_STRAIGHT differs
    plain = ode_decode(policy, p[:1], torch.tensor([[Intent.TURN_RIGHT]]), cfg_weight=1.5, num_steps=2)[0, 0]
    assert not torch.allclose(got[0, 1], plain, atol=1e-3)
