"""TensorDict modules around :class:`~dial_trl.policy.model.FlowPolicy` (DIAL §3.1–3.4).

- :class:`IntentFlowActor` samples a trajectory conditioned on the ``intent`` key: under RANDOM exploration with the
  configured stochastic sampler (CPS, η = 0.5, as DIAL §4.1), under DETERMINISTIC/MODE/MEAN with the ODE. It writes
  the action in metres, the chain, the grid and the path log-prob (``action_log_prob``). ``get_dist(td)`` replays a
  stored chain under the current parameters in one batched call, so TorchRL losses that call
  ``actor.get_dist(td).log_prob(action)`` (``ClipPPOLoss``, our GRPO loss) use it unchanged.
- :class:`DeploymentPolicy`: intent classifier → argmax intent → ODE with CFG, as one module (DIAL §3.1 inference).

Prefix sharing: with ``share_prefix=True`` and a batch of at least two dims [..., K], the observation at index 0 of
the last batch dim is encoded once and used by all K rollouts (the [scenes, K] layout of the grouped collector).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import InteractionType, TensorDictModuleBase
from tensordict.nn.probabilistic import interaction_type

from dial_trl import flow_time, keys
from dial_trl.flow_time import NUM_STEPS
from dial_trl.intents import NULL_INTENT
from dial_trl.policy.deployment import check_min_confidence, deploy, eval_mode, intent_logits
from dial_trl.policy.guidance import DEPLOYMENT_WEIGHT, adaptive_cfg_weight, check_cfg_slope
from dial_trl.policy.model import FlowPolicy
from dial_trl.policy.samplers import (
    SAMPLERS,
    NoiseShard,
    replay_step_log_prob,
    sample_chain,
    standard_normal,
    stochastic_step_count,
)
from dial_trl.policy.samplers import noise_window as window_mask

FLOW_OUT_KEYS = (keys.CHAIN, keys.TIMES, keys.STEP_LOG_PROB, keys.NOISE_LEVEL, keys.CFG_WEIGHT)


#: Why a flow path distribution cannot be sampled or have an entropy, said wherever TorchRL would ask for either.
NO_SAMPLE_OR_ENTROPY = (
    "FlowPathDistribution replays stored chains: it has no entropy and cannot draw new samples (a flow path has no "
    "tractable entropy, and sampling is the actor's forward pass). With torchrl's ClipPPOLoss pass "
    "entropy_bonus=False; MultiIntentGRPOLoss needs neither"
)


class FlowPathDistribution:
    """The path distribution of stored chains under the current parameters.

    ``log_prob(action)`` returns the path log-prob [*] (sum over stochastic steps); ``step_log_prob`` [*, N].
    It is defined for the stored sample only: ``action`` must equal the chain's endpoint (the batch's action), or
    a :class:`ValueError` says so — another trajectory has no path under these chains. ``entropy``, ``sample`` and
    ``rsample`` raise :class:`NotImplementedError` naming the way out (:data:`NO_SAMPLE_OR_ENTROPY`).
    """

    has_rsample = False

    def __init__(self, step_log_prob: torch.Tensor, endpoint: torch.Tensor):
        self.step_log_prob = step_log_prob
        self._endpoint = endpoint

    def log_prob(self, value: torch.Tensor | None = None) -> torch.Tensor:
        if value is not None:
            if value.shape != self._endpoint.shape:
                raise ValueError(
                    f"action shape {tuple(value.shape)} does not match the stored chain {tuple(self._endpoint.shape)}"
                )
            if value is not self._endpoint and not torch.equal(value.to(self._endpoint.dtype), self._endpoint):
                raise ValueError(
                    "log_prob(action): the action differs from the stored chain's endpoint; the path log-prob is "
                    "that of the stored sample (pass the batch's own action), another trajectory has no path here"
                )
        return self.step_log_prob.sum(-1)

    def entropy(self) -> torch.Tensor:
        """Not defined: a flow path has no tractable entropy under the current parameters (each step's Gaussian
        transition has a parameter-free σ, so its entropy would carry no gradient, and the marginal over the
        endpoint has none in closed form)."""
        raise NotImplementedError(NO_SAMPLE_OR_ENTROPY)

    def sample(self, sample_shape: torch.Size | tuple[int, ...] = ()) -> torch.Tensor:
        """Not defined: new samples come from the actor's forward pass (:data:`NO_SAMPLE_OR_ENTROPY`)."""
        raise NotImplementedError(NO_SAMPLE_OR_ENTROPY)

    def rsample(self, sample_shape: torch.Size | tuple[int, ...] = ()) -> torch.Tensor:
        """Not defined, as :meth:`sample`."""
        raise NotImplementedError(NO_SAMPLE_OR_ENTROPY)


def _flat_obs(td: TensorDictBase, obs_keys: Sequence[str], share_prefix: bool) -> tuple[dict, torch.Tensor, int]:
    """Observation dict over the rows to encode, and the prefix row of every sample."""
    batch = td.batch_size
    m = batch.numel()
    if share_prefix and len(batch) >= 2:
        k = batch[-1]
        src = td[..., 0]
        g = m // k
        for key in obs_keys:  # one scene per group, or index 0 would stand in for other scenes' observations
            full, first = td.get(key), src.get(key)
            if not torch.equal(full, first.unsqueeze(len(batch) - 1).expand_as(full)):
                raise ValueError(
                    f"share_prefix=True encodes the observation at index 0 of the last batch dim for the whole "
                    f"group, but {key!r} differs along that dim of the batch {tuple(batch)}: the batch is not "
                    "[scenes, K] (a [K, scenes] layout?). Transpose it, or build the actor with share_prefix=False"
                )
        obs = {key: src.get(key).reshape(g, *src.get(key).shape[len(batch) - 1 :]) for key in obs_keys}
        group = torch.arange(g, device=td.device).repeat_interleave(k)
    else:
        obs = {key: td.get(key).reshape(m, *td.get(key).shape[len(batch) :]) for key in obs_keys}
        group = torch.arange(m, device=td.device)
    return obs, group, m


class IntentFlowActor(TensorDictModuleBase):
    """Intent-conditioned flow actor with stored chains and path log-probs (see module doc).

    Args:
        policy: the network (encoder, flow head, classifier, normalisation).
        sampler: ``"cps"`` (DIAL §4.1) or ``"sde"`` for RANDOM exploration; ``"ode"`` makes it deterministic.
        noise_level: η for CPS (DIAL: 0.5) or a for the Flow-GRPO SDE.
        num_steps: denoising steps N (default 10).
        cfg_weight: CFG weight w while sampling (1 = no guidance; RL samples pure intent-conditional proposals).
        cfg_slope: α ≥ 0 of the intent-adaptive weight w + α·(max_j p_j − p_c) (:mod:`dial_trl.policy.guidance`),
            p the policy's classifier on the scene at sampling time; 0: the fixed weight w. Each sample's weight is
            stored (``cfg_weight`` key) and replay uses it, so later changes of the classifier do not move the
            ratio.
        share_prefix: encode the scene once per group along the last batch dim (the recipes' setting: a [G, K]
            batch's K samples share their scene); False encodes every sample, for batches of unrelated scenes.
        default_interaction: what to do when no exploration type is set (RANDOM: this is the RL actor).
        noise_window: W, how many steps draw noise (:func:`~dial_trl.policy.samplers.noise_window`); the others
            are ODE steps and the path log-prob, its replay, the ratio and the k3 KL cover the window only. None:
            every step (DIAL §3.4, the default).
        noise_window_start: the window's first step (0: from t = 1, the noisiest steps), or ``"random"``: drawn
            anew for every batch from the sampling generator, uniformly over the positions that fit (MixGRPO's
            sliding window, drawn rather than scheduled). The window of each sample is stored
            (``flow.stochastic_steps``) and replay uses it.

    Example (``td`` holds the observation keys and ``intent``)::

        actor = IntentFlowActor(policy)
        td = actor(td)                                     # action, chain, action_log_prob
        ratio = (actor.get_dist(td).log_prob(td["action"]) - td["action_log_prob"]).exp()   # 1 before updates
    """

    def __init__(
        self,
        policy: FlowPolicy,
        sampler: str = "cps",
        *,
        noise_level: float = 0.5,
        num_steps: int = NUM_STEPS,
        cfg_weight: float = 1.0,
        cfg_slope: float = 0.0,
        intent_key: str = keys.INTENT,
        action_key: str = keys.ACTION,
        share_prefix: bool = True,
        default_interaction: InteractionType = InteractionType.RANDOM,
        noise_window: int | None = None,
        noise_window_start: int | str = 0,
    ):
        super().__init__()
        if sampler not in SAMPLERS:
            raise ValueError(f"sampler must be one of {SAMPLERS}, got {sampler!r}")
        if noise_window is not None:
            if sampler == "ode":
                raise ValueError("a noise window needs a stochastic sampler (cps or sde), not 'ode'")
            if noise_window_start != "random" and not isinstance(noise_window_start, int):
                raise ValueError(f"noise_window_start is a step index or 'random', got {noise_window_start!r}")
            start = 0 if noise_window_start == "random" else noise_window_start
            if window_mask(sampler, num_steps, noise_window, start) is None:  # validates; None: the whole path
                noise_window, noise_window_start = None, 0  # so nothing is drawn for its position either
        self.noise_window, self.noise_window_start = noise_window, noise_window_start
        if sampler != "ode" and noise_level <= 0:
            raise ValueError("a stochastic sampler needs noise_level > 0 (use sampler='ode' for none)")
        self.policy = policy
        self.sampler, self.noise_level, self.num_steps, self.cfg_weight = sampler, noise_level, num_steps, cfg_weight
        self.cfg_slope = check_cfg_slope(cfg_slope)
        self.intent_key, self.action_key = intent_key, action_key
        #: TorchRL's convention ``<action_key>_log_prob``; losses built on this actor read it from here.
        self.log_prob_key = f"{action_key}_log_prob" if isinstance(action_key, str) else keys.ACTION_LOG_PROB
        self.share_prefix = share_prefix
        self.default_interaction = default_interaction
        self.in_keys = [*policy.observation_keys, intent_key]
        self.out_keys = [action_key, self.log_prob_key, *FLOW_OUT_KEYS]
        if noise_window is not None:
            self.out_keys.append(keys.STOCHASTIC_STEPS)

    def _intent(self, td: TensorDictBase, m: int) -> torch.Tensor:
        intent = td.get(self.intent_key, None)
        if intent is None:
            raise KeyError(
                f"IntentFlowActor needs the conditioning intent {self.intent_key!r} in its input, and the batch has "
                "none (SceneBanditEnv emits no intent). Collect with MultiIntentCollector, which assigns one per "
                "sample, or write one first (e.g. the scene's logged intent 'scene.gt_intent', or NULL = 8 for "
                "unconditional sampling)"
            )
        intent = intent.reshape(m).long()
        bad = (intent < 0) | (intent > NULL_INTENT)
        if bad.any():
            raise ValueError(
                f"intent {int(intent[bad][0])} is outside the vocabulary: 0–{NULL_INTENT - 1} are the eight driving "
                f"intents (dial_trl.intents.INTENT_NAMES) and {NULL_INTENT} is NULL (unconditional)"
            )
        return intent

    def _stochastic(self) -> bool:
        mode = interaction_type() or self.default_interaction
        return mode == InteractionType.RANDOM and self.sampler != "ode"

    def _window(self, sampler: str, generator: torch.Generator | None, device: torch.device) -> torch.Tensor | None:
        """This batch's stochastic-step mask [N] (None: every step)."""
        if self.noise_window is None:
            return None
        start = self.noise_window_start
        if start == "random":  # every rank draws the same start from the same seeded stream (NoiseShard)
            fits = stochastic_step_count(sampler, self.num_steps) - self.noise_window + 1
            where = generator.device if generator is not None else "cpu"
            start = int(torch.randint(fits, (), generator=generator, device=where))
        return window_mask(sampler, self.num_steps, self.noise_window, start, device=device)

    def _velocity_fn(self, prefix: torch.Tensor):
        return lambda x, t, intent, group: self.policy.velocity(prefix[group], x, t, intent)

    def forward(
        self, td: TensorDictBase, generator: torch.Generator | None = None, shard: NoiseShard | None = None
    ) -> TensorDictBase:
        """Sample; ``generator`` seeds the noise, ``shard`` says these rows are part of a larger batch whose noise
        is drawn whole (one rank's groups under torchrun, :class:`~dial_trl.policy.samplers.NoiseShard`)."""
        obs, group, m = _flat_obs(td, self.policy.observation_keys, self.share_prefix)
        intent = self._intent(td, m)
        stochastic = self._stochastic()
        sampler = self.sampler if stochastic else "ode"
        noise_level = self.noise_level if stochastic else 0.0
        times = flow_time.time_grid(self.num_steps, device=td.device)
        with eval_mode(self.policy):
            prefix = self.policy.encode(obs)
            weight: float | torch.Tensor = self.cfg_weight
            if self.cfg_slope > 0:  # one weight per sample, from the classifier on its scene's prefix
                logits = self.policy.intent_logits(prefix)[group]
                weight = adaptive_cfg_weight(logits, intent[:, None], self.cfg_weight, self.cfg_slope)[:, 0].detach()
            window = self._window(sampler, generator, td.device) if stochastic else None
            shape = (m, keys.FUTURE_STEPS, keys.WAYPOINT_DIM)
            noise = standard_normal(shape, generator=generator, device=td.device, shard=shard)
            chain, step_lp = sample_chain(
                self._velocity_fn(prefix),
                noise,
                intent,
                group,
                times=times,
                sampler=sampler,
                noise_level=noise_level,
                cfg_weight=weight,
                null_intent=NULL_INTENT,
                generator=generator,
                shard=shard,
                stochastic_steps=window,
            )
        batch = td.batch_size
        if window is not None:
            td.set(keys.STOCHASTIC_STEPS, window.expand(*batch, -1).clone())
        chain = chain.detach()
        td.set(self.action_key, self.policy.normalizer.denormalize_action(chain[:, -1]).reshape(*batch, -1, 2))
        td.set(keys.CHAIN, chain.reshape(*batch, *chain.shape[1:]))
        td.set(keys.TIMES, times.expand(*batch, -1).clone())
        td.set(keys.STEP_LOG_PROB, step_lp.detach().reshape(*batch, -1))
        td.set(self.log_prob_key, step_lp.detach().sum(-1).reshape(batch))
        td.set(keys.NOISE_LEVEL, torch.full(batch, noise_level, device=td.device))
        if isinstance(weight, torch.Tensor):
            td.set(keys.CFG_WEIGHT, weight.detach().reshape(batch))
        else:
            td.set(keys.CFG_WEIGHT, torch.full(batch, weight, device=td.device))
        return td

    def replay_step_log_prob(self, td: TensorDictBase) -> torch.Tensor:
        """Per-step log-probs [*, N] of the stored chains under the current parameters (differentiable)."""
        obs, group, m = _flat_obs(td, self.policy.observation_keys, self.share_prefix)
        chain = td.get(keys.CHAIN)
        batch = td.batch_size
        chain = chain.reshape(m, *chain.shape[len(batch) :])
        times = td.get(keys.TIMES).reshape(m, -1)[0]
        noise = td.get(keys.NOISE_LEVEL).reshape(m)
        cfg = td.get(keys.CFG_WEIGHT).reshape(m)
        if not torch.all(noise == noise[0]):
            raise ValueError("replay needs one noise level per batch")
        # one weight for the batch (fixed guidance) or each sample's own (the intent-adaptive weight)
        weight = float(cfg[0]) if bool(torch.all(cfg == cfg[0])) else cfg.float()
        if float(noise[0]) <= 0:
            raise ValueError("these chains were sampled deterministically (ODE): they have no path log-prob")
        intent = self._intent(td, m)
        window = td.get(keys.STOCHASTIC_STEPS, None)
        window = None if window is None else window.reshape(m, -1)
        with eval_mode(self.policy):  # same mode as sampling: no dropout
            prefix = self.policy.encode(obs)
            lp = replay_step_log_prob(
                self._velocity_fn(prefix),
                chain,
                intent,
                group,
                times=times,
                sampler=self.sampler,
                noise_level=float(noise[0]),
                cfg_weight=weight,
                null_intent=NULL_INTENT,
                stochastic_steps=window,
            )
        return lp.reshape(*batch, -1)

    @torch.no_grad()
    def predict_intent(self, td: TensorDictBase) -> torch.Tensor:
        """The intent classifier's argmax [*] on the scene prefix (the 'predicted' strategy, deployment)."""
        obs, _, m = _flat_obs(td, self.policy.observation_keys, False)
        return intent_logits(self.policy, obs).argmax(-1).reshape(td.batch_size)

    def get_dist(self, td: TensorDictBase) -> FlowPathDistribution:
        """TorchRL convention: a distribution whose ``log_prob`` is the replayed path log-prob."""
        return FlowPathDistribution(self.replay_step_log_prob(td), td.get(self.action_key))


class DeploymentPolicy(TensorDictModuleBase):
    """Classifier intent → ODE with CFG weight w → trajectory (DIAL §3.1 inference), as one module.

    Writes ``intent_logits`` [*, 8], ``intent`` [*, 1] (the classifier's argmax, unless ``use_given_intent``;
    NULL where the classifier's top probability is below ``min_confidence``, which then decodes unguided) and the
    action in metres [*, 20, 2].
    """

    def __init__(
        self,
        policy: FlowPolicy,
        *,
        num_steps: int = NUM_STEPS,
        cfg_weight: float = DEPLOYMENT_WEIGHT,
        use_given_intent: bool = False,
        unconditional: bool = False,
        min_confidence: float = 0.0,
        action_key: str = keys.ACTION,
    ):
        super().__init__()
        self.policy, self.num_steps, self.cfg_weight = policy, num_steps, cfg_weight
        self.min_confidence = check_min_confidence(min_confidence)
        self.use_given_intent, self.unconditional = use_given_intent, unconditional
        self.action_key = action_key
        self.in_keys = list(policy.observation_keys) + ([keys.INTENT] if use_given_intent else [])
        self.out_keys = [keys.INTENT_LOGITS, keys.INTENT, action_key]

    @torch.no_grad()
    def forward(self, td: TensorDictBase) -> TensorDictBase:
        obs, _, m = _flat_obs(td, self.policy.observation_keys, False)
        given = td.get(keys.INTENT).reshape(m) if self.use_given_intent and not self.unconditional else None
        out = deploy(
            self.policy,
            obs,
            cfg_weight=self.cfg_weight,
            num_steps=self.num_steps,
            unconditional=self.unconditional,
            intent=given,
            min_confidence=self.min_confidence,
        )
        batch = td.batch_size
        td.set(keys.INTENT_LOGITS, out.logits.reshape(*batch, -1))
        if not self.use_given_intent:
            td.set(keys.INTENT, out.intent.reshape(*batch, 1))
        td.set(self.action_key, out.trajectory.reshape(*batch, -1, 2))
        return td


def check_replay(actor: IntentFlowActor, td: TensorDictBase, tolerance: float = 1e-2) -> float:
    """Right after sampling, replayed path log-probs must equal the stored ones (flow spec; DIAL §3.4).

    Returns the max |log ratio|; raises ``RuntimeError`` above ``tolerance`` (sampler and replay disagree:
    a train/eval mismatch, CFG applied in one and not the other, or a changed grid).
    """
    with torch.no_grad():
        replayed = actor.get_dist(td).log_prob(td.get(actor.action_key))
    err = float((replayed - td.get(actor.log_prob_key)).abs().max())
    if err > tolerance:
        raise RuntimeError(
            f"replayed log-probs differ from the stored ones by {err:.3g} (max |log ratio|); refusing to train"
        )
    return err
