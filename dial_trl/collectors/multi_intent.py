"""The grouped collector of multi-intent GRPO (DIAL §3.2).

Per scene it draws K = C·S rollouts whose conditioning intents follow a strategy:

- ``"multi"`` (DIAL main): all C = 8 intents × S samples each (S = 2: K = 16), "an intent-balanced proposal group
  that spans the entire intent set, not ... multiple noise seeds drawn from a single intent";
- the single-intent baselines (DIAL §4.4), C = 1 and S = K noise seeds of one intent: ``"gt"`` (the logged
  future's geometric intent), ``"predicted"`` (the deployment classifier's argmax), ``"top_rater"`` (the
  highest-rated rater trajectory's intent; a label-leakage upper bound) and ``"random"`` (a uniform draw per scene
  at every batch);
- ``"none"``, the plain Flow-GRPO control: every sample conditioned on the NULL intent (C = 1, S = K), i.e. GRPO
  without intents — from an ordinary-SFT checkpoint, the question "does the intent help at all?".

Each batch is a TensorDict [G, K] — one row per scene group — carrying the policy's outputs (action, chain,
``action_log_prob``), ``intent`` [G, K, 1], ``sample_index`` [G, K], ``group_id`` [G, K], the scene index, and the
env's step output under ``"next"`` (``reward``, ``rfs``, ``rfs_inside``). The policy encodes each scene's prefix
once when it shares prefixes along the last dim (:class:`~dial_trl.policy.actor.IntentFlowActor` with
``share_prefix=True``).

Any env with batch size [G, K] whose observations are constant along K, and any policy that reads ``intent``,
can be used; ``gt``/``top_rater`` need the env to expose those intents, ``predicted`` needs ``intent_predictor``.

Multi-process (torchrun): with ``world_size`` N each rank's env holds its G/N groups of the global
batch (:class:`~dial_trl.envs.SceneBanditEnv` with ``rank``/``world_size``); the collector of rank r then draws
every random number of the *global* batch — the random strategy's intents and the policy's sampling noise (a
policy whose ``forward`` takes ``shard``, :class:`~dial_trl.policy.samplers.NoiseShard`) — and keeps its rows.
Each sample therefore gets what one process would have drawn for it, and the generator state is the same on
every rank and at every world size.
"""

from __future__ import annotations

import inspect
import time
import warnings
from collections import OrderedDict
from collections.abc import Callable, Iterator

import torch
from tensordict import TensorDictBase
from tensordict.nn import InteractionType, set_interaction_type
from torchrl.collectors import BaseCollector
from torchrl.envs import EnvBase

from dial_trl import keys
from dial_trl.intents import NULL_INTENT, NUM_INTENTS
from dial_trl.policy.samplers import NoiseShard

STRATEGIES = ("multi", "gt", "predicted", "top_rater", "random", "none")


def intents_and_samples(strategy: str, num_intents: int, samples_per_intent: int) -> tuple[int, int]:
    """(C, S) of a strategy given S: ``multi`` uses C = ``num_intents`` intents × S samples; a single-intent
    strategy C = 1."""
    if strategy not in STRATEGIES:
        raise ValueError(f"strategy must be one of {STRATEGIES}, got {strategy!r}")
    return (num_intents, samples_per_intent) if strategy == "multi" else (1, samples_per_intent)


def split_group(strategy: str, num_intents: int, group_size: int) -> tuple[int, int]:
    """(C, S) of a scene group of K = ``group_size`` samples: ``multi`` spreads them over C = ``num_intents``
    intents, S = K / C each (DIAL §3.2: C = 8, S = 2); a single-intent strategy is C = 1, S = K (DIAL §4.4, the
    same K). The one place S is derived from K and C."""
    c = num_intents if strategy == "multi" else 1
    if group_size % c:
        raise ValueError(
            f"a group of K = {group_size} samples cannot be split over C = {c} intents for {strategy!r} (S = K / C)"
        )
    return intents_and_samples(strategy, num_intents, group_size // c)


def intent_layout(strategy: str, num_intents: int, samples_per_intent: int) -> tuple[int, int]:
    """Deprecated name of :func:`intents_and_samples` (given S; beside :func:`split_group`, given K)."""
    warnings.warn("intent_layout is now intents_and_samples", DeprecationWarning, stacklevel=2)
    return intents_and_samples(strategy, num_intents, samples_per_intent)


def group_layout(strategy: str, num_intents: int, group_size: int) -> tuple[int, int]:
    """Deprecated name of :func:`split_group`."""
    warnings.warn("group_layout is now split_group", DeprecationWarning, stacklevel=2)
    return split_group(strategy, num_intents, group_size)


def assign_intents(
    strategy: str,
    num_groups: int,
    num_intents: int,
    samples_per_intent: int,
    *,
    scene_intent: torch.Tensor | None = None,
    generator: torch.Generator | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Intents [G, K] and sample indices [G, K] for one batch.

    ``multi``: intents 0,0,1,1,…,C−1,C−1 (S each); single-intent strategies: one intent per group, from
    ``scene_intent`` [G] (gt/predicted/top_rater), a uniform draw (random) or NULL for every sample (none).
    """
    c, s = intents_and_samples(strategy, num_intents, samples_per_intent)
    k = c * s
    if strategy == "multi":
        intents = torch.arange(c).repeat_interleave(s).expand(num_groups, k)
        sample = torch.arange(s).repeat(c).expand(num_groups, k)
        return intents.clone(), sample.clone()
    if strategy == "none":
        per_group = torch.full((num_groups,), NULL_INTENT, dtype=torch.long)
    elif strategy == "random":
        per_group = torch.randint(0, NUM_INTENTS, (num_groups,), generator=generator)
    else:
        if scene_intent is None:
            raise ValueError(f"strategy {strategy!r} needs the scene intents")
        per_group = scene_intent.reshape(num_groups).long()
    return per_group[:, None].expand(num_groups, k).clone(), torch.arange(k).expand(num_groups, k).clone()


class MultiIntentCollector(BaseCollector):
    """Collect GRPO groups from a [G, K] env (see module doc).

    Args:
        env: a batch-locked env with batch size [G, K], e.g. :class:`~dial_trl.envs.SceneBanditEnv`.
        policy: reads the observation and ``intent``; writes ``action`` and ``action_log_prob``.
        strategy: one of :data:`STRATEGIES`.
        num_intents: C of the multi strategy (DIAL: 8).
        samples_per_intent: S; None (the default) derives it from the env's group size K (:func:`split_group`:
            K / C for multi, K for the single-intent strategies); given, it must agree with K.
        intent_predictor: td [G] → intents [G], for ``"predicted"``.
        frames_per_batch: TorchRL's name for a batch's size in samples; a batch is one step of the [G, K] env,
            so it is G·K, and another value is refused (None: G·K).
        total_frames: stop after this many samples, as TorchRL's collectors (−1: never); a count that is no
            multiple of G·K is rounded up to whole batches, with a warning, as TorchRL rounds it.
        total_batches: deprecated, ``total_frames = total_batches · G·K``.
        seed: seed of the policy's sampling noise and of the random strategy.
        rank, world_size: this process's place in a torchrun job; the env holds this rank's groups (module doc).
    """

    def __init__(
        self,
        env: EnvBase,
        policy: Callable[..., TensorDictBase],
        strategy: str = "multi",
        *,
        num_intents: int = NUM_INTENTS,
        samples_per_intent: int | None = None,
        intent_predictor: Callable[[TensorDictBase], torch.Tensor] | None = None,
        frames_per_batch: int | None = None,
        total_frames: int = -1,
        total_batches: int | None = None,
        seed: int = 0,
        rank: int = 0,
        world_size: int = 1,
    ):
        super().__init__()
        if env.batch_dims != 2:
            raise ValueError(f"env batch size must be [G, K] (scene groups, samples); got {tuple(env.batch_size)}")
        if samples_per_intent is None:
            c, samples_per_intent = split_group(strategy, num_intents, env.batch_size[-1])
        c, s = intents_and_samples(strategy, num_intents, samples_per_intent)
        if env.batch_size[-1] != c * s:
            raise ValueError(
                f"env batch size must be [G, K={c * s}] for strategy {strategy!r} with C={c}, S={s}; "
                f"got {tuple(env.batch_size)}"
            )
        if strategy == "predicted" and intent_predictor is None:
            raise ValueError("strategy 'predicted' needs an intent_predictor")
        self.env, self.policy, self.strategy = env, policy, strategy
        self.num_intents, self.samples_per_intent = num_intents, samples_per_intent
        self.intent_predictor = intent_predictor
        per_batch = env.batch_size.numel()
        if frames_per_batch is not None and frames_per_batch != per_batch:
            raise ValueError(
                f"frames_per_batch {frames_per_batch}: a batch is one step of the [G, K] = {tuple(env.batch_size)} "
                f"env, {per_batch} samples; choose G and K in the env instead"
            )
        if total_batches is not None:
            warnings.warn(
                "MultiIntentCollector(total_batches=...) is deprecated: pass total_frames (TorchRL's name), "
                "total_batches x G x K",
                DeprecationWarning,
                stacklevel=2,
            )
            if total_frames != -1:
                raise ValueError("give total_frames or the deprecated total_batches, not both")
            total_frames = -1 if total_batches < 0 else total_batches * per_batch
        if total_frames >= 0 and total_frames % per_batch:
            rounded = -(-total_frames // per_batch) * per_batch
            warnings.warn(
                f"total_frames {total_frames} is no multiple of the batch's {per_batch} samples: rounded up to "
                f"{rounded}",
                UserWarning,
                stacklevel=2,
            )
            total_frames = rounded
        self.total_frames = total_frames
        self.total_batches = -1 if total_frames < 0 else total_frames // per_batch
        self.trajs_per_batch = None
        self.requested_frames_per_batch = per_batch
        self.frames_per_batch = per_batch
        self._batches = 0
        self.generator = torch.Generator().manual_seed(seed)
        forward = getattr(policy, "forward", policy)
        params = inspect.signature(forward).parameters
        self._policy_takes_generator = "generator" in params
        if world_size > 1 and not ("generator" in params and "shard" in params):
            raise ValueError(
                "a multi-process collector needs a policy whose forward takes generator= and shard= (e.g. "
                "IntentFlowActor), so that every rank draws the global batch's noise and keeps its rows"
            )
        self.rank, self.world_size = rank, world_size
        self.timings: dict[str, float] = {}

    def _scene_intent(self, td: TensorDictBase) -> torch.Tensor | None:
        if self.strategy == "gt":
            return td.get(keys.SCENE_GT_INTENT)[:, 0]
        if self.strategy == "top_rater":
            return td.get(keys.SCENE_TOP_RATER_INTENT)[:, 0]
        if self.strategy == "predicted":
            return self.intent_predictor(td[:, 0])
        return None

    @torch.no_grad()
    def rollout(self) -> TensorDictBase:
        """One batch of groups: reset → assign intents → sample → score."""
        td = self.env.reset()
        g, k = td.batch_size
        rows = slice(self.rank * g, (self.rank + 1) * g)  # this rank's groups of the global batch
        if self.strategy == "random":  # drawn for the global batch, this rank's rows kept (module doc)
            intents, sample = assign_intents(
                "random", g * self.world_size, self.num_intents, self.samples_per_intent, generator=self.generator
            )
            intents, sample = intents[rows], sample[rows]
        else:
            intents, sample = assign_intents(
                self.strategy, g, self.num_intents, self.samples_per_intent, scene_intent=self._scene_intent(td)
            )
        td.set(keys.INTENT, intents.unsqueeze(-1).to(td.device))
        td.set(keys.SAMPLE_INDEX, sample.to(td.device))
        t0 = time.perf_counter()
        with set_interaction_type(InteractionType.RANDOM):
            if self.world_size > 1:
                shard = NoiseShard(g * k * self.world_size, slice(rows.start * k, rows.stop * k))
                td = self.policy(td, generator=self.generator, shard=shard)
            elif self._policy_takes_generator:
                td = self.policy(td, generator=self.generator)
            else:
                td = self.policy(td)
        t1 = time.perf_counter()
        td = self.env.step(td)
        self.timings = {"policy": t1 - t0, "env_step": time.perf_counter() - t1}
        self._batches += 1
        return td

    def iterator(self) -> Iterator[TensorDictBase]:
        while self.total_batches < 0 or self._batches < self.total_batches:
            yield self.rollout()

    def set_seed(self, seed: int, static_seed: bool = False) -> int:
        self.generator.manual_seed(seed)
        return self.env.set_seed(seed, static_seed=static_seed)

    def state_dict(self) -> OrderedDict:
        env_state = self.env.sampler_state() if hasattr(self.env, "sampler_state") else {}
        return OrderedDict(batches=self._batches, generator=self.generator.get_state(), env=env_state)

    def load_state_dict(self, state_dict: OrderedDict) -> None:
        self._batches = state_dict["batches"]
        self.generator.set_state(state_dict["generator"])
        if state_dict.get("env") and hasattr(self.env, "load_sampler_state"):
            self.env.load_sampler_state(state_dict["env"])

    def shutdown(self, timeout: float | None = None, close_env: bool = True, raise_on_error: bool = True) -> None:
        if close_env and not self.env.is_closed:
            self.env.close()
