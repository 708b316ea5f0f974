"""Stage 1's loss: intent-conditioned flow matching with CFG dropout, scene dropout, counterfactual and
ambiguous frames, and the intent classifier (DIAL §3.1)."""

import pytest
import torch
from tensordict import TensorDict

from dial_trl import flow_time, keys
from dial_trl.intents import NULL_INTENT
from dial_trl.objectives.flow_matching import FlowMatchingLoss
from dial_trl.policy.model import FlowPolicy
from dial_trl.policy.normalizer import Normalizer

#: no evaluation until the end of a short run, and none of the adherence decodes then


def frames(n=12, seed=0):
    g = torch.Generator().manual_seed(seed)
    return TensorDict(
        {
            keys.STATE: torch.randn(n, 16, 6, generator=g),
            keys.INIT_SPEED: torch.rand(n, 1, generator=g) * 10,
            keys.ROUTE: torch.randint(0, 4, (n, 1), generator=g),
            keys.BEV: torch.randint(0, 256, (n, 3, 64, 64), generator=g, dtype=torch.uint8),
            keys.ACTION: torch.randn(n, 20, 2, generator=g) * 5,
            keys.INTENT: torch.randint(0, 8, (n, 1), generator=g),
        },
        batch_size=[n],
    )


def tiny_policy():
    torch.manual_seed(0)
    return FlowPolicy(Normalizer.identity(), dim=32, encoder_depth=1, head_depth=1, heads=2, conditioning="additive")


def test_output_keys_and_backward_reaches_every_parameter():
    policy = tiny_policy()
    out = FlowMatchingLoss(policy, p_scene_drop=0.0, classifier_trains_encoder=True)(frames())
    assert set(out.keys()) == {
        "loss_flow",
        "loss_intent",
        "intent_accuracy",
        "cfg_drop_fraction",
        "scene_drop_fraction",
    }
    (out["loss_flow"] + out["loss_intent"]).backward()
    missing = [n for n, p in policy.named_parameters() if p.grad is None or p.grad.abs().sum() == 0]
    assert missing == []


def test_flow_loss_equals_hand_computation():
    policy = tiny_policy()
    td = frames(6)
    loss_fn = FlowMatchingLoss(policy, p_drop=0.0, p_scene_drop=0.0, classifier_trains_encoder=True)
    torch.manual_seed(11)
    got = loss_fn(td)["loss_flow"]
    torch.manual_seed(11)
    t = flow_time.sample_training_time((6,))
    eps = torch.randn(6, 20, 2)
    torch.rand(6)  # the dropout draw
    a = td[keys.ACTION]
    x_t = t[:, None, None] * eps + (1 - t[:, None, None]) * a
    prefix = policy.encode({k: td[k] for k in policy.observation_keys})
    v = policy.velocity(prefix, x_t, t, td[keys.INTENT].reshape(-1))
    assert torch.allclose(got, ((v - (eps - a)) ** 2).mean(), atol=1e-6)


def test_cfg_dropout_rate_is_respected_and_uses_null():
    policy = tiny_policy()
    seen = []
    real = policy.head.forward
    policy.head.forward = lambda x, t, intent, prefix: (seen.append(intent.clone()), real(x, t, intent, prefix))[1]
    loss_fn = FlowMatchingLoss(policy, p_drop=0.3, p_scene_drop=0.0, classifier_trains_encoder=True)
    torch.manual_seed(0)
    big = frames(2000)
    big[keys.BEV] = torch.zeros(2000, 3, 8, 8, dtype=torch.uint8)  # cheap images
    out = loss_fn(big)
    dropped = (seen[-1] == NULL_INTENT).float().mean()
    assert abs(float(dropped) - 0.3) < 0.04 and float(out["cfg_drop_fraction"]) == pytest.approx(float(dropped))
    kept = seen[-1] != NULL_INTENT
    assert torch.equal(seen[-1][kept], big[keys.INTENT].reshape(-1)[kept])
    FlowMatchingLoss(policy, unconditional=True, p_scene_drop=0.0, classifier_trains_encoder=True)(frames())
    assert (seen[-1] == NULL_INTENT).all()


def test_counterfactual_frames_keep_their_intent_and_do_not_train_the_classifier():
    policy = tiny_policy()
    seen = []
    real = policy.head.forward
    policy.head.forward = lambda x, t, intent, prefix: (seen.append(intent.clone()), real(x, t, intent, prefix))[1]
    torch.manual_seed(0)
    batch = frames(400)
    batch[keys.BEV] = torch.zeros(400, 3, 8, 8, dtype=torch.uint8)
    cf = torch.arange(400) % 2 == 1  # every other frame is a counterfactual demonstration
    batch[keys.COUNTERFACTUAL] = cf
    out = FlowMatchingLoss(policy, p_drop=0.5, p_scene_drop=0.0, classifier_trains_encoder=True)(batch)
    dropped = seen[-1] == NULL_INTENT
    assert not dropped[cf].any() and 0.35 < float(dropped[~cf].float().mean()) < 0.65
    # the classifier's loss is the cross-entropy over the logged frames only (by hand from the same logits)
    with torch.no_grad():
        policy.eval()
        logits = policy.intent_logits(policy.encode({k: batch[k] for k in policy.observation_keys}))
    ce = torch.nn.functional.cross_entropy(logits[~cf], batch[keys.INTENT].reshape(-1)[~cf])
    assert float(out["loss_intent"]) == pytest.approx(0.5 * float(ce), rel=1e-5)


def test_a_detached_classifier_leaves_the_encoder_to_the_flow_loss():
    """classifier_trains_encoder=False: the same losses, but the classifier's cross-entropy sends no gradient
    into the scene encoder (the default sends some), while it still trains the classifier head."""
    td = frames(8)
    grads = {}
    for flag in (True, False):
        policy = tiny_policy()
        torch.manual_seed(3)
        out = FlowMatchingLoss(policy, classifier_trains_encoder=flag, p_scene_drop=0.0)(td)
        out["loss_intent"].backward()
        grads[flag] = (
            max(p.grad.abs().max() if p.grad is not None else 0.0 for p in policy.encoder.parameters()),
            max(p.grad.abs().max() for p in policy.classifier.parameters()),
            out["loss_flow"].detach(),
            out["loss_intent"].detach(),
        )
    assert grads[True][0] > 0 and grads[False][0] == 0
    assert grads[False][1] > 0
    assert torch.equal(grads[True][2], grads[False][2]) and torch.equal(grads[True][3], grads[False][3])


def test_bad_p_drop_is_rejected():
    with pytest.raises(ValueError):
        FlowMatchingLoss(tiny_policy(), p_drop=1.5, p_scene_drop=0.0, classifier_trains_encoder=True)
    for bad in (-0.1, 0.95):  # negative, or p_drop + p_scene_drop > 1
        with pytest.raises(ValueError, match="p_scene_drop"):
            FlowMatchingLoss(tiny_policy(), p_drop=0.1, p_scene_drop=bad, classifier_trains_encoder=True)


def test_scene_dropout_gives_the_head_a_zero_prefix_and_keeps_the_intent():
    """u < p_drop: NULL intent with the scene; p_drop <= u < p_drop + p_scene_drop: the intent without the scene;
    the loss equals the hand computation from the same randomness, and the classifier still sees the scene."""
    policy = tiny_policy()
    td = frames(6)
    u = torch.tensor([0.05, 0.15, 0.25, 0.35, 0.5, 0.9])  # NULL, no scene, no scene, with both, with both, both
    t = torch.full((6,), 0.4)
    eps = torch.randn(6, 20, 2, generator=torch.Generator().manual_seed(3))
    td.update({keys.FLOW_TIME: t, keys.FLOW_NOISE: eps, keys.FLOW_DROP_UNIFORM: u})
    out = FlowMatchingLoss(policy, p_drop=0.1, p_scene_drop=0.2, classifier_trains_encoder=True)(td)
    a = td[keys.ACTION]
    prefix = policy.encode({k: td[k] for k in policy.observation_keys})
    cond = td[keys.INTENT].reshape(-1).clone()
    cond[0] = NULL_INTENT
    no_scene = torch.tensor([False, True, True, False, False, False])
    head_prefix = torch.where(no_scene[:, None, None], torch.zeros_like(prefix), prefix)
    x_t = t[:, None, None] * eps + (1 - t[:, None, None]) * a
    v = policy.velocity(head_prefix, x_t, t, cond)
    assert float(out["loss_flow"]) == pytest.approx(float(((v - (eps - a)) ** 2).mean()), rel=1e-6)
    assert float(out["scene_drop_fraction"]) == pytest.approx(2 / 6)
    assert float(out["cfg_drop_fraction"]) == pytest.approx(1 / 6)
    # off by default: the same randomness gives the plain loss (the zero prefix is never used)
    plain = FlowMatchingLoss(policy, p_drop=0.1, p_scene_drop=0.0, classifier_trains_encoder=True)(td)
    v_plain = policy.velocity(prefix, x_t, t, cond)
    assert float(plain["loss_flow"]) == pytest.approx(float(((v_plain - (eps - a)) ** 2).mean()), rel=1e-6)
    assert float(plain["scene_drop_fraction"]) == 0.0


def test_ambiguous_frames_train_the_null_branch_with_their_scene():
    """keys.AMBIGUOUS_INTENT: NULL intent whatever u says, the scene kept even where u asks for scene dropout;
    a counterfactual demonstration keeps its intent (as with CFG dropout); the loss is the hand computation."""
    policy = tiny_policy()
    td = frames(6)
    u = torch.tensor([0.05, 0.15, 0.15, 0.5, 0.5, 0.9])  # NULL, no scene, no scene, both, both, both
    ambiguous = torch.tensor([False, True, False, True, False, True])
    counterfactual = torch.tensor([False, False, False, False, False, True])
    t = torch.full((6,), 0.7)
    eps = torch.randn(6, 20, 2, generator=torch.Generator().manual_seed(4))
    td.update(
        {
            keys.FLOW_TIME: t,
            keys.FLOW_NOISE: eps,
            keys.FLOW_DROP_UNIFORM: u,
            keys.AMBIGUOUS_INTENT: ambiguous,
            keys.COUNTERFACTUAL: counterfactual,
        }
    )
    out = FlowMatchingLoss(policy, p_drop=0.1, p_scene_drop=0.2, classifier_trains_encoder=True)(td)
    a = td[keys.ACTION]
    prefix = policy.encode({k: td[k] for k in policy.observation_keys})
    cond = td[keys.INTENT].reshape(-1).clone()
    cond[[0, 1, 3]] = NULL_INTENT  # frame 0 by u; frames 1 and 3 ambiguous; frame 5 ambiguous but counterfactual
    no_scene = torch.tensor([False, False, True, False, False, False])  # frame 1 asked for it but is ambiguous
    head_prefix = torch.where(no_scene[:, None, None], torch.zeros_like(prefix), prefix)
    x_t = t[:, None, None] * eps + (1 - t[:, None, None]) * a
    with torch.no_grad():
        v = policy.velocity(head_prefix, x_t, t, cond)
    assert float(out["loss_flow"].detach()) == pytest.approx(float(((v - (eps - a)) ** 2).mean()), rel=1e-6)
    assert float(out["cfg_drop_fraction"]) == pytest.approx(3 / 6)
    assert float(out["scene_drop_fraction"]) == pytest.approx(1 / 6)


def test_ambiguous_labels_are_those_near_a_rule_threshold():
    """Hand-built 5 s trajectories at 4 Hz: constant deceleration from 10 m/s, so Δv = v_end − v0 = −a·4.75 s
    exactly (v_end is the mean speed over the last 0.5 s); the speed threshold at 10 m/s is max(2, 0.1·10) = 2."""
    from dial_trl.intents import Intent, ambiguous_labels, label_intents

    t = torch.arange(1, 21, dtype=torch.float64) * 0.25

    def braking(dv, lateral=0.0):
        a = -dv / 4.75
        x = 10 * t - a * t**2 / 2
        y = lateral * (t / 5) ** 2 * (3 - 2 * t / 5)  # a smooth shift to `lateral` metres, level at the end
        return torch.stack([x, y], -1)

    trajs = torch.stack([braking(0.0), braking(-2.1), braking(-3.0), braking(-1.9), braking(-2.1, lateral=3.5)])
    v0 = torch.full((5,), 10.0, dtype=torch.float64)
    assert label_intents(trajs, v0).tolist() == [
        Intent.CRUISE,
        Intent.DECELERATE,
        Intent.DECELERATE,
        Intent.CRUISE,
        Intent.LANE_CHANGE_LEFT,
    ]
    # within 10% of the 2 m/s threshold: −2.1 and −1.9; −3.0 and 0 are clear. The lane change with −2.1 m/s is
    # not ambiguous: lane changes outrank speed changes, so the speed threshold cannot change its label.
    assert ambiguous_labels(trajs, v0, 0.1).tolist() == [False, True, False, True, False]
    assert ambiguous_labels(trajs, v0, 0.04).tolist() == [False, False, False, False, False]  # 2.1 ∉ [1.92, 2.08)
    assert not ambiguous_labels(trajs, v0, 0.0).any()
    for bad in (-0.1, 1.0):
        with pytest.raises(ValueError, match="margin"):
            ambiguous_labels(trajs, v0, bad)


def test_a_delta_timestamps_batch_is_refused_naming_the_key():
    """A LeRobotDataset read with delta_timestamps={"action": [...]} stacks frames, action [B, T, 20, 2]: once a
    matmul shape error deep in the flow head."""
    td = frames(4)
    td[keys.ACTION] = td[keys.ACTION].unsqueeze(1).expand(4, 3, 20, 2).clone()
    with pytest.raises(ValueError, match=r"'action' is \(4, 3, 20, 2\).*load it without delta_timestamps"):
        FlowMatchingLoss(tiny_policy())(td)
    td = frames(4)
    td[keys.STATE] = td[keys.STATE].unsqueeze(1).expand(4, 2, 16, 6).clone()
    with pytest.raises(ValueError, match=r"'observation.state' is \(4, 2, 16, 6\)"):
        FlowMatchingLoss(tiny_policy())(td)
