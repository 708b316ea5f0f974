"""How the SFT recipe cuts one global batch over torchrun ranks so that the update is the single-process one
(dial_trl/runtime/distributed.py says what is sharded and what replicated): every rank draws the global batch's
flow randomness and keeps its contiguous slice (:func:`global_slice`); DDP averages the equal per-rank gradients.
GRPO's minibatches of whole scene groups, weighted by each rank's share, are the library's
(:mod:`dial_trl.objectives.grpo_update`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from tensordict import TensorDict

from dial_trl import keys

if TYPE_CHECKING:
    from dial_trl.objectives.flow_matching import FlowMatchingLoss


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
