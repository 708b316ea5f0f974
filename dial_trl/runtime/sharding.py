"""How the recipes cut one global batch over torchrun ranks so that the update is the single-process one
(dial_trl/runtime/distributed.py says what is sharded and what replicated).

- SFT (:func:`global_slice`): every rank draws the global batch's flow randomness and keeps its contiguous slice;
  DDP averages the equal per-rank gradients.
- GRPO (:func:`minibatch_loss`): a minibatch is a set of whole scene groups of the global batch; each rank weights
  the loss of the groups it holds by their share of the minibatch, and one all-reduce sums the gradients.
  :func:`accumulate_minibatch` runs the same backward pass in microbatches of samples (gradient accumulation).
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase

from dial_trl import keys
from dial_trl.objectives.flow_matching import FlowMatchingLoss
from dial_trl.objectives.grpo import MultiIntentGRPOLoss, grouped_advantages, sample_zero_spread
from dial_trl.runtime.distributed import Distributed


def global_slice(batch: TensorDict, loss_fn: FlowMatchingLoss, shard: slice, world_size: int) -> TensorDict:
    """This rank's slice of the global ``batch``, with the global batch's flow randomness (drawn here exactly as
    one process would draw it) and the intent loss's denominator (logged frames over all ranks / world size),
    so that averaging the ranks' gradients gives the single-process gradient."""
    n = batch.batch_size[0]
    t, noise, drop_u = loss_fn.draw_randomness(n)
    logged = ~batch[keys.COUNTERFACTUAL].reshape(n).bool()
    part = batch[shard].clone(False)
    part.set(keys.FLOW_TIME, t[shard])
    part.set(keys.FLOW_NOISE, noise[shard])
    if drop_u is not None:
        part.set(keys.FLOW_DROP_UNIFORM, drop_u[shard])
    denominator = logged.sum().clamp(min=1).float() / world_size
    part.set(keys.FLOW_INTENT_DENOMINATOR, denominator.expand(part.batch_size[0]).clone())
    return part


def minibatch_loss(
    loss_fn: MultiIntentGRPOLoss, batch: TensorDictBase, groups: torch.Tensor, dist: Distributed
) -> tuple[dict[str, torch.Tensor], torch.Tensor | None]:
    """The GRPO loss of the minibatch of scene groups ``groups`` (indices into the global batch) → (its outputs,
    the loss to backpropagate, or None when this rank holds none of its groups).

    One process: ``loss_fn(batch[groups])``. Under torchrun this rank holds groups r·g … (r + 1)·g − 1 of the
    global batch (``g`` its own count); it computes the loss on those in the minibatch and weights it by their
    share of the minibatch, so that summing the ranks' gradients (:meth:`Distributed.sum_gradients`) gives the
    one-process gradient of the mean over all its samples. The outputs are the same weighted sums; ``ratio_std``
    and ``ESS`` are rebuilt from the global first and second moments of the ratio (population std, as the loss).
    """
    if not dist.enabled:
        out = loss_fn(batch[groups])
        return {k: v.detach() for k, v in out.items()}, out["loss_objective"] + out["loss_kl_to_ref"]
    mine, share = _local_groups(batch, groups, dist)
    loss, local = None, dict.fromkeys([*loss_fn.out_keys, "ratio_sq_mean"], 0.0)
    if mine.numel():
        out = loss_fn(batch[mine.to(batch.device)])
        loss = (out["loss_objective"] + out["loss_kl_to_ref"]) * share
        _add_outputs(local, loss_fn, out, share)
    return _moments_to_outputs(dist.sum(local)), loss


def accumulate_minibatch(
    loss_fn: MultiIntentGRPOLoss,
    batch: TensorDictBase,
    groups: torch.Tensor,
    dist: Distributed,
    microbatch: int,
) -> dict[str, torch.Tensor]:
    """:func:`minibatch_loss` with the backward pass in microbatches of at most ``microbatch`` samples, so that a
    scene group of K samples need not fit on the device at once (not in DIAL). The gradients accumulate in the
    parameters' ``.grad``; the outputs are returned.

    The advantages and zero-spread flags are computed first on whole groups (DIAL eq. (3) needs the group's mean
    and std), then the samples are cut into chunks: several whole groups ``[g', K]`` when ``microbatch >= K``,
    else slices ``[1, m]`` of one group, so a chunk always holds samples of one scene per row (the actor's shared
    prefix replay). Each chunk's loss is weighted by its share of the minibatch (and of this rank's share under
    torchrun), so the accumulated gradient is the one of :func:`minibatch_loss` up to float summation order."""
    if microbatch < 1:
        raise ValueError(f"microbatch must be at least 1 sample, got {microbatch}")
    mine, share = _local_groups(batch, groups, dist)  # one process: every group, share 1
    local = dict.fromkeys([*loss_fn.out_keys, "ratio_sq_mean"], 0.0)
    if mine.numel():
        td = batch[mine.to(batch.device)]
        group_key = loss_fn.tensor_keys.group_id
        adv, zero = grouped_advantages(td, loss_fn.tensor_keys.reward, -1, group_key, loss_fn.advantage_eps)
        td.set(loss_fn.tensor_keys.advantage, adv.detach().unsqueeze(-1))
        td.set(loss_fn.tensor_keys.zero_spread, sample_zero_spread(td, zero, -1, group_key))
        g, k = td.batch_size
        if microbatch >= k:
            per = microbatch // k
            chunks = [td[i : i + per] for i in range(0, g, per)]
        else:
            chunks = [td[i : i + 1, j : j + microbatch] for i in range(g) for j in range(0, k, microbatch)]
        for chunk in chunks:
            weight = share * chunk.numel() / td.numel()
            out = loss_fn(chunk)
            ((out["loss_objective"] + out["loss_kl_to_ref"]) * weight).backward()
            _add_outputs(local, loss_fn, out, weight)
    return _moments_to_outputs(dist.sum(local))  # one process: the sums themselves


def _local_groups(batch: TensorDictBase, groups: torch.Tensor, dist: Distributed) -> tuple[torch.Tensor, float]:
    """The minibatch's groups this rank holds (indices into its own batch) and their share of the minibatch."""
    g = batch.batch_size[0]
    mine = groups[(groups >= dist.rank * g) & (groups < (dist.rank + 1) * g)] - dist.rank * g
    return mine, mine.numel() / groups.numel()


def _add_outputs(acc: dict[str, float], loss_fn: MultiIntentGRPOLoss, out: TensorDictBase, weight: float) -> None:
    for key in loss_fn.out_keys:
        acc[key] += float(out[key].detach()) * weight
    acc["ratio_sq_mean"] += (float(out["ratio_std"]) ** 2 + float(out["ratio_mean"]) ** 2) * weight  # E[r^2]


def _moments_to_outputs(total: dict[str, float]) -> dict[str, torch.Tensor]:
    """Weighted sums of the loss outputs → the outputs; ``ratio_std`` and ``ESS`` from the ratio's first and second
    moments (population std, as the loss)."""
    total = dict(total)
    mean, sq = total["ratio_mean"], total.pop("ratio_sq_mean")
    total["ratio_std"] = max(sq - mean**2, 0.0) ** 0.5
    total["ESS"] = min(mean**2 / sq, 1.0) if sq > 0 else 0.0  # (sum r)^2 / (n sum r^2)
    return {k: torch.tensor(v) for k, v in total.items()}
