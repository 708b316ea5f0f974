"""The GRPO update of DIAL §3.4 from TorchRL pieces: a replay buffer of whole scene groups, a sampler of group
minibatches that is the same on every torchrun rank, and one update step.

One iteration of multi-intent GRPO, as the recipe runs it::

    buffer = scene_group_buffer(collector.generator, num_minibatches=2)
    for batch in collector:                      # [G, K]: C intents x S samples per scene (DIAL §3.2)
        buffer.empty()
        buffer.extend(batch)                     # GroupAdvantage: DIAL eq. (3) within each scene, at write time
        for epoch in range(update_epochs):
            for minibatch in buffer:             # [m, K]: whole scene groups (their shared prefix stays whole)
                grpo_update(loss_fn, optimizer, minibatch, buffer.sampler.share)

- :func:`scene_group_buffer` is a TorchRL ``ReplayBuffer`` whose ``LazyTensorStorage`` holds one element per scene
  group (a ``[K]`` TensorDict), with :class:`~dial_trl.objectives.grpo.GroupAdvantage` as its write transform
  (``keep_groups=True``) and :class:`SceneGroupSampler` as its sampler. Iterating it is one pass: the minibatches of
  one permutation of the groups.
- :class:`SceneGroupSampler` draws that permutation over the *global* batch's groups (every rank draws the same one
  from the same generator) and gives each rank the groups of the minibatch it holds, with their share of the
  minibatch (:attr:`SceneGroupSampler.share`): weighting each rank's loss by it and summing the gradients over the
  ranks gives the one-process gradient of the minibatch's mean loss.
- :func:`grpo_update` is one optimizer step on a minibatch: the loss (in microbatches of samples if asked: gradient
  accumulation, not in DIAL), the step skipped when every group of the minibatch has zero spread (no signal: DAPO's
  dynamic-sampling filter, not in DIAL; skipping also keeps Adam's moments from moving the weights), gradients
  summed across ranks, clipped, then the step. A non-finite loss or gradient norm raises :class:`NonFiniteUpdate`
  before anything is stepped.

Why not TorchRL's ``SamplerWithoutReplacement``: it samples elements of one process's storage; here a minibatch is
a set of groups of the global batch, the same on every rank, and a rank may hold none of it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Protocol

import torch
from tensordict import NestedKey, TensorDictBase
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.data.replay_buffers.samplers import Sampler

from dial_trl import keys
from dial_trl.objectives.grpo import ADVANTAGE_EPS, GroupAdvantage, MultiIntentGRPOLoss

if TYPE_CHECKING:
    from collections.abc import Iterable


class Ranks(Protocol):
    """What the update needs of a multi-process job (``dial_trl.runtime.distributed.Distributed`` is one)."""

    rank: int
    world_size: int

    @property
    def enabled(self) -> bool: ...

    def sum(self, metrics: dict[str, float]) -> dict[str, float]: ...

    def sum_gradients(self, parameters: Iterable[torch.nn.Parameter]) -> None: ...


class SceneGroupSampler(Sampler):
    """Minibatches of whole scene groups over the global batch of ``world_size`` ranks (module doc).

    Args:
        num_minibatches: minibatches per pass; a pass is ``torch.randperm(G).chunk(num_minibatches)`` over the
            G = ``len(storage) · world_size`` groups of the global batch, drawn when the pass starts (``chunk``'s
            pieces of ⌈G / num_minibatches⌉ groups: fewer minibatches when that does not divide evenly).
        generator: where the permutation is drawn from (the recipe: the collector's, so a checkpoint of the
            collector holds the sampler's state too).
        rank, world_size: this process's place; its storage holds groups ``rank·g … (rank + 1)·g − 1`` of the
            global batch (g = ``len(storage)``), as :class:`~dial_trl.envs.SceneBanditEnv` deals them.

    After each :meth:`sample`, :attr:`share` is the fraction of the minibatch's groups this rank holds (1 in one
    process) and :attr:`groups` their global indices.
    """

    requires_shared_state = True

    def __init__(self, num_minibatches: int, *, generator: torch.Generator, rank: int = 0, world_size: int = 1):
        if num_minibatches < 1:
            raise ValueError(f"num_minibatches must be at least 1, got {num_minibatches}")
        if not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} is not one of the {world_size} ranks")
        self.num_minibatches, self.generator = num_minibatches, generator
        self.rank, self.world_size = rank, world_size
        self._pending: list[torch.Tensor] = []
        self._ran_out = False
        self.share, self.groups = 1.0, torch.empty(0, dtype=torch.long)

    def sample(self, storage: Any, batch_size: int) -> tuple[torch.Tensor, dict]:
        """This rank's groups of the pass's next minibatch (indices into its storage); ``batch_size`` is unused
        (the pass's chunks set the minibatch sizes)."""
        g = len(storage)
        if g == 0:
            raise RuntimeError("the buffer holds no scene group: extend it with a collected batch first")
        if not self._pending:
            self._pending = list(
                torch.randperm(g * self.world_size, generator=self.generator).chunk(self.num_minibatches)
            )
        groups = self._pending.pop(0)
        self._ran_out = not self._pending
        first = self.rank * g
        mine = groups[(groups >= first) & (groups < first + g)] - first
        self.share, self.groups = mine.numel() / groups.numel(), groups
        return mine, {"share": self.share, "groups": groups}

    @property
    def ran_out(self) -> bool:
        return self._ran_out

    @ran_out.setter
    def ran_out(self, value: bool) -> None:
        self._ran_out = value

    def _empty(self) -> None:
        self._pending, self._ran_out = [], False

    def state_dict(self) -> dict[str, Any]:
        # The permutation's state is the generator's (saved by its owner); a pass never spans a checkpoint.
        return {}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self._empty()

    def dumps(self, path: Any) -> None:
        return None

    def loads(self, path: Any) -> None:
        self._empty()


def scene_group_buffer(
    capacity: int,
    generator: torch.Generator,
    *,
    num_minibatches: int = 2,
    rank: int = 0,
    world_size: int = 1,
    group_size: int | None = None,
    reward_key: NestedKey = ("next", keys.REWARD),
    advantage_eps: float = ADVANTAGE_EPS,
    device: torch.device | str = "cpu",
) -> ReplayBuffer:
    """A TorchRL ``ReplayBuffer`` of whole scene groups with DIAL eq. (3) computed at write time (module doc).

    ``capacity``: the scene groups this rank collects per iteration (the storage is allocated for them, on
    ``device``: where the loss runs). ``extend`` takes ``[G, K]`` (or ``[G, K, 1]``) batches; iterating gives one
    pass of ``[m, K]`` minibatches (:class:`SceneGroupSampler`). ``group_size`` (K) is checked when given, else taken
    from the first batch; ``reward_key`` and ``advantage_eps`` must be the loss's (its ``tensor_keys.reward`` and
    ``advantage_eps``). ``num_minibatches`` defaults to the recipe's (``--optim.minibatches``).
    """
    sampler = SceneGroupSampler(num_minibatches, generator=generator, rank=rank, world_size=world_size)
    return ReplayBuffer(
        storage=LazyTensorStorage(capacity, device=device),
        sampler=sampler,
        transform=GroupAdvantage(reward_key=reward_key, eps=advantage_eps, group_size=group_size, keep_groups=True),
        batch_size=1,  # unused: the sampler's pass sets the minibatches
    )


class NonFiniteUpdate(FloatingPointError):
    """A minibatch's loss or gradient norm is NaN or infinite; nothing was stepped. ``what`` names it, ``value``
    is its value (both sums for the loss)."""

    def __init__(self, what: str, detail: str):
        super().__init__(f"non-finite {what}{detail}")
        self.what, self.detail = what, detail


def grpo_update(
    loss_fn: MultiIntentGRPOLoss,
    optimizer: torch.optim.Optimizer,
    minibatch: TensorDictBase,
    share: float = 1.0,
    *,
    microbatch: int = 0,
    grad_clip: float = 1.0,
    ranks: Ranks | None = None,
) -> dict[str, float]:
    """One optimizer step of GRPO on ``minibatch`` ``[m, K]`` (module doc) → its outputs (the loss's, summed over
    the ranks), ``grad_norm`` and ``skipped`` (1.0 when every group had zero spread: no step).

    ``share``: this rank's part of the minibatch (:attr:`SceneGroupSampler.share`; 1 in one process); its loss is
    weighted by it so that the gradients summed over ``ranks`` are the one-process gradient. ``microbatch`` > 0
    runs the backward pass in chunks of at most that many samples (several whole groups when it is at least K,
    else slices of one group). ``grad_clip``: the global norm the gradients are clipped to (``--optim.grad_clip``).
    """
    params = [p for group in optimizer.param_groups for p in group["params"]]
    optimizer.zero_grad(set_to_none=True)
    out, loss = _minibatch_loss(loss_fn, minibatch, share, ranks, microbatch)
    total = out["loss_objective"] + out["loss_kl_to_ref"]
    if not torch.isfinite(total):
        raise NonFiniteUpdate("loss", f" ({out['loss_objective'].item()} + {out['loss_kl_to_ref'].item()})")
    skip = float(out["zero_spread_fraction"]) >= 1.0
    if loss is not None and not skip:
        loss.backward()
    if ranks is not None:
        ranks.sum_gradients(params)
    grad_norm = torch.nn.utils.clip_grad_norm_(params, grad_clip)
    if not torch.isfinite(grad_norm):
        raise NonFiniteUpdate("gradient norm", f" ({float(grad_norm)})")
    if not skip:
        optimizer.step()
    return {**{k: float(v) for k, v in out.items()}, "grad_norm": float(grad_norm), "skipped": float(skip)}


def _minibatch_loss(
    loss_fn: MultiIntentGRPOLoss, td: TensorDictBase, share: float, ranks: Ranks | None, microbatch: int
) -> tuple[dict[str, torch.Tensor], torch.Tensor | None]:
    """(the minibatch's outputs, the loss to backpropagate or None once it was, in microbatches, or when this rank
    holds none of the minibatch). One process without microbatches: the loss's own outputs. Otherwise the outputs
    are weighted sums, with ``ratio_std`` and ``ESS`` rebuilt from the ratio's first and second moments
    (population std, as the loss)."""
    multi = ranks is not None and ranks.enabled
    if not multi and not microbatch:
        out = loss_fn(td)
        return {k: v.detach() for k, v in out.items()}, out["loss_objective"] + out["loss_kl_to_ref"]
    if microbatch < 0:
        raise ValueError(f"microbatch must be at least 1 sample (or 0: one pass), got {microbatch}")
    local = dict.fromkeys([*loss_fn.out_keys, "ratio_sq_mean"], 0.0)
    loss = None
    n = td.batch_size.numel()  # (TensorDict.numel() is 1 for an empty batch)
    if n:
        if microbatch:
            for chunk in _microbatches(td, microbatch):
                weight = share * chunk.batch_size.numel() / n
                out = loss_fn(chunk)
                ((out["loss_objective"] + out["loss_kl_to_ref"]) * weight).backward()
                _add_outputs(local, loss_fn, out, weight)
        else:
            out = loss_fn(td)
            loss = (out["loss_objective"] + out["loss_kl_to_ref"]) * share
            _add_outputs(local, loss_fn, out, share)
    return _moments_to_outputs(ranks.sum(local) if multi else _as_float64(local)), loss


def _microbatches(td: TensorDictBase, microbatch: int) -> list[TensorDictBase]:
    """Chunks of at most ``microbatch`` samples, one scene per row: whole groups ``[g', K]`` when ``microbatch``
    is at least K, else slices ``[1, m]`` of one group (the actor's shared-prefix replay needs one scene per row).
    The advantages were computed on whole groups before (the buffer's GroupAdvantage)."""
    g, k = td.batch_size
    if microbatch >= k:
        per = microbatch // k
        return [td[i : i + per] for i in range(0, g, per)]
    return [td[i : i + 1, j : j + microbatch] for i in range(g) for j in range(0, k, microbatch)]


def _as_float64(values: dict[str, float]) -> dict[str, float]:
    """What a one-rank all-reduce of ``values`` returns (float64 round trip), so one process and one rank agree."""
    names = list(values)
    return dict(zip(names, torch.tensor([float(values[k]) for k in names], dtype=torch.float64).tolist(), strict=True))


def _add_outputs(acc: dict[str, float], loss_fn: MultiIntentGRPOLoss, out: TensorDictBase, weight: float) -> None:
    for key in loss_fn.out_keys:
        acc[key] += float(out[key].detach()) * weight
    acc["ratio_sq_mean"] += (float(out["ratio_std"]) ** 2 + float(out["ratio_mean"]) ** 2) * weight  # E[r^2]


def _moments_to_outputs(total: dict[str, float]) -> dict[str, torch.Tensor]:
    total = dict(total)
    mean, sq = total["ratio_mean"], total.pop("ratio_sq_mean")
    total["ratio_std"] = max(sq - mean**2, 0.0) ** 0.5
    total["ESS"] = min(mean**2 / sq, 1.0) if sq > 0 else 0.0  # (sum r)^2 / (n sum r^2)
    return {k: torch.tensor(v) for k, v in total.items()}
