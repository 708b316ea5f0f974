"""Intent-conditioned CFG flow-matching imitation loss (DIAL §3.1, stage 1).

With the logged future a (normalised), noise ε ~ N(0, I) and a flow time t from pi0's distribution
(t = Beta(1.5, 1)·0.999 + 0.001; :func:`dial_trl.flow_time.sample_training_time`):

    x_t = t·ε + (1 − t)·a,      u = ε − a,      loss_flow = E ‖v_θ(x_t, t, c̃, scene) − u‖² / (T·d)

where the conditioning intent c̃ is the rule-derived label c, replaced by NULL with probability ``p_drop``
(classifier-free-guidance dropout: "the same generator learns both conditional and unconditional action
distributions"). Optionally (``p_scene_drop``, not in DIAL) a further share of the frames keeps its intent but
loses its scene: the flow head sees a zero prefix, so it must learn from the intent alone what the maneuver looks
like (independent condition dropout, as in multi-condition CFG). One uniform u per frame decides both, exclusively:
u < p_drop → NULL intent; p_drop ≤ u < p_drop + p_scene_drop → no scene. Frames marked ``keys.AMBIGUOUS_INTENT``
(not in DIAL: a label near a rule boundary, :func:`dial_trl.intents.ambiguous_labels`) always take NULL and keep their
scene, so an intent is only ever learnt from demonstrations that clearly show it. The intent classifier on the pooled
prefix is trained jointly with cross-entropy, ``loss_intent = coef · CE(logits, c)``; with
``classifier_trains_encoder=False`` (not in DIAL) it reads a detached prefix, so its gradient stops at the classifier
head and does not teach the shared scene encoder to predict the intent — information that would make the intent token
redundant for the flow head (reports/notes/2026-12-17-intents-that-steer.md). With ``unconditional=True``
every sample uses NULL: the "ordinary SFT" mode-collapse baseline of DIAL §4.2, same network and data.

Example:
    >>> from dial_trl.policy.model import FlowPolicy
    >>> from dial_trl.policy.normalizer import Normalizer
    >>> loss_fn = FlowMatchingLoss(FlowPolicy(Normalizer.identity(), dim=32, encoder_depth=1, head_depth=1))
    >>> sorted(loss_fn.out_keys)[:2]
    ['cfg_drop_fraction', 'intent_accuracy']
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torchrl.objectives import LossModule

from dial_trl import flow_time, keys
from dial_trl.intents import NULL_INTENT
from dial_trl.policy.model import FlowPolicy

#: CFG dropout rate. DIAL does not state p_drop; 0.1 is the common choice for classifier-free guidance (Ho &
#: Salimans 2022 found 0.1–0.2 best; conditional diffusion/flow policies such as pi0.5's discrete-condition
#: training use ~0.1).
DEFAULT_P_DROP = 0.1
#: Share of frames that keep their intent but lose their scene (not in DIAL; the recipe default, measured with
#: the detached classifier: reports/notes/2026-12-17-intents-that-steer.md).
DEFAULT_P_SCENE_DROP = 0.1


class FlowMatchingLoss(LossModule):
    """TorchRL loss for stage-1 imitation: ``loss_flow`` and ``loss_intent`` (see module doc).

    Args:
        policy: the :class:`FlowPolicy` (its normaliser maps logged actions to the flow space).
        p_drop: CFG dropout probability of the intent to NULL.
        p_scene_drop: probability that a frame keeps its intent but the flow head gets a zero prefix (no scene);
            0 trains exactly as without the option. Default 0.1 (not in DIAL).
        intent_coef: weight of the classifier cross-entropy.
        classifier_trains_encoder: whether the classifier's cross-entropy also trains the shared scene encoder
            (True: DIAL's joint training); False (default, not in DIAL) trains the classifier head on a detached
            prefix, so only the flow loss shapes what the prefix encodes — with ``p_scene_drop=0.1`` more intent
            adherence and deployment RFS (reports/notes/2026-12-17-intents-that-steer.md).
        unconditional: train without intents (the ordinary-SFT baseline).
        time_alpha, time_beta, time_min: the Beta time distribution (pi0 defaults).

    Frames with ``demo.counterfactual`` True (:data:`dial_trl.keys.COUNTERFACTUAL`: another maneuver demonstrated
    from a logged state) are never dropped to NULL and do not train the classifier, so the NULL branch and the
    classifier stay the logged driver's while the conditional branch learns every demonstrated maneuver.
    """

    @dataclass
    class _AcceptedKeys:
        action: str = keys.ACTION
        intent: str = keys.INTENT

    default_keys = _AcceptedKeys
    out_keys = ["loss_flow", "loss_intent", "intent_accuracy", "cfg_drop_fraction", "scene_drop_fraction"]

    def __init__(
        self,
        policy: FlowPolicy,
        *,
        p_drop: float = DEFAULT_P_DROP,
        p_scene_drop: float = DEFAULT_P_SCENE_DROP,
        intent_coef: float = 0.5,
        classifier_trains_encoder: bool = False,
        unconditional: bool = False,
        time_alpha: float = flow_time.TIME_ALPHA,
        time_beta: float = flow_time.TIME_BETA,
        time_min: float = flow_time.TIME_MIN,
    ):
        super().__init__()
        if not 0.0 <= p_drop <= 1.0:
            raise ValueError(f"p_drop must be in [0, 1], got {p_drop}")
        if not (0.0 <= p_scene_drop and p_drop + p_scene_drop <= 1.0):
            raise ValueError(f"p_scene_drop must be >= 0 with p_drop + p_scene_drop <= 1, got {p_scene_drop}")
        self.p_scene_drop = p_scene_drop
        self.policy: nn.Module = policy
        self.p_drop, self.intent_coef, self.unconditional = p_drop, intent_coef, unconditional
        self.classifier_trains_encoder = classifier_trains_encoder
        self.time_alpha, self.time_beta, self.time_min = time_alpha, time_beta, time_min

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass  # no value estimator: advantages are group-relative (or given)

    def draw_randomness(
        self, n: int, *, device: torch.device | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """The randomness of a batch of ``n`` frames from torch's default generator, in the order
        :meth:`forward` draws it: flow times [n], noise [n, 20, 2], dropout uniforms [n] (None when
        unconditional). Multi-process training draws it for the global batch on every rank and passes each
        rank's slice as ``flow.time`` / ``flow.noise`` / ``flow.drop_uniform``, so any world size trains on the
        same samples as one process."""
        t = flow_time.sample_training_time(
            (n,), alpha=self.time_alpha, beta=self.time_beta, t_min=self.time_min, device=device
        )
        noise = torch.randn(n, keys.FUTURE_STEPS, keys.WAYPOINT_DIM, device=device)
        drop_u = None if self.unconditional else torch.rand(n, device=device)
        return t, noise, drop_u

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        td = tensordict.reshape(-1)
        n = td.batch_size[0]
        keys.check_frame_shapes(
            td, [*self.policy.observation_keys, self.tensor_keys.action, self.tensor_keys.intent], 1
        )
        obs = {k: td.get(k) for k in self.policy.observation_keys}
        actions = self.policy.normalizer.normalize_action(td.get(self.tensor_keys.action).float())
        labels = td.get(self.tensor_keys.intent).reshape(n).long()
        prefix = self.policy.encode(obs)
        t, noise, drop_u = td.get(keys.FLOW_TIME, None), td.get(keys.FLOW_NOISE, None), None
        if t is None or noise is None:  # drawn here, in this order: time, noise, dropout uniforms
            t, noise, drop_u = self.draw_randomness(n, device=actions.device)
        else:
            drop_u = td.get(keys.FLOW_DROP_UNIFORM, None)
        x_t = flow_time.interpolate(actions, noise, t)
        counterfactual = td.get(keys.COUNTERFACTUAL, None)
        logged = (
            torch.ones(n, dtype=torch.bool, device=actions.device)
            if counterfactual is None
            else ~counterfactual.reshape(n).bool()
        )
        if self.unconditional:
            drop = torch.ones(n, dtype=torch.bool, device=actions.device)
        else:  # counterfactual demonstrations always keep their intent: NULL stays the logged driver's branch
            if drop_u is None:
                drop_u = torch.rand(n, device=actions.device)
            drop = drop_u.reshape(n) < self.p_drop
            ambiguous = td.get(keys.AMBIGUOUS_INTENT, None)
            if ambiguous is not None:  # a label the rule could as well have made another: NULL branch only
                drop = drop | ambiguous.reshape(n).bool()
            drop = drop & logged
        cond = torch.where(drop, torch.full_like(labels, NULL_INTENT), labels)
        no_scene = torch.zeros(n, dtype=torch.bool, device=actions.device)
        head_prefix = prefix
        if self.p_scene_drop > 0 and not self.unconditional:  # off: nothing drawn or computed beyond the plain loss
            no_scene = (drop_u.reshape(n) >= self.p_drop) & (drop_u.reshape(n) < self.p_drop + self.p_scene_drop)
            no_scene = no_scene & ~drop  # an ambiguous frame's NULL sample keeps its scene
            head_prefix = torch.where(no_scene[:, None, None], torch.zeros_like(prefix), prefix)
        v = self.policy.velocity(head_prefix, x_t, t, cond)
        loss_flow = ((v - flow_time.target_velocity(actions, noise)) ** 2).mean()
        logits = self.policy.intent_logits(prefix if self.classifier_trains_encoder else prefix.detach())
        # the classifier learns the logged driver's intent only (counterfactual frames share its observation)
        ce = nn.functional.cross_entropy(logits, labels, reduction="none")
        denominator = td.get(keys.FLOW_INTENT_DENOMINATOR, None)
        denominator = logged.sum().clamp(min=1) if denominator is None else denominator.reshape(-1)[0]
        loss_intent = self.intent_coef * (ce * logged).sum() / denominator
        return TensorDict(
            {
                "loss_flow": loss_flow,
                "loss_intent": loss_intent,
                "intent_accuracy": ((logits.argmax(-1) == labels) & logged).sum().detach() / logged.sum().clamp(min=1),
                "cfg_drop_fraction": drop.float().mean(),
                "scene_drop_fraction": no_scene.float().mean(),
            },
            batch_size=[],
        )
