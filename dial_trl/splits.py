"""Deterministic RL-train / held-out split of the rater-labelled pool by a hash of ``sequence_id`` (DIAL §4.1).

DIAL splits the 438 RFS-labelled validation sequences into 338 for RL training and 100 held out, "by a
deterministic hash of sequence_id ... with split_seed=43". The paper does not publish the hash, so ours is:
rank every sequence by ``sha256(f"{split_seed}:{sequence_id}")`` and hold out the ``num_held_out`` lowest. The
sizes are exact for any pool (not a Bernoulli draw), the assignment depends only on the ids and the seed (not on
their order or on the machine), and it applies unchanged to real WOD-E2E ``context.name`` sequence ids.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from typing import TYPE_CHECKING

import torch

if TYPE_CHECKING:
    from dial_trl.data import Benchmark

SPLIT_SEED = 43  # DIAL §4.1
NUM_HELD_OUT = 100  # DIAL §4.1: 338 RL-train / 100 held-out of 438
POOL_SIZE = 438  # DIAL §4.1: the RFS-labelled validation pool


def held_out_count(num_sequences: int) -> int:
    """How many of a pool's sequences are held out: DIAL's 100 of 438, scaled to the pool's size (rounded, at
    least 1, at most 100), so a smaller benchmark keeps the paper's proportion."""
    return min(NUM_HELD_OUT, max(1, round(NUM_HELD_OUT * num_sequences / POOL_SIZE)))


def sequence_hash(sequence_id: str, split_seed: int = SPLIT_SEED) -> str:
    """Hex sha256 of ``"{split_seed}:{sequence_id}"``; the sort key of the split."""
    return hashlib.sha256(f"{split_seed}:{sequence_id}".encode()).hexdigest()


def split_sequences(
    sequence_ids: Sequence[str], num_held_out: int = NUM_HELD_OUT, split_seed: int = SPLIT_SEED
) -> tuple[list[str], list[str]]:
    """Return ``(rl_train, held_out)`` sequence ids, each sorted as in the input.

    Raises ``ValueError`` on duplicate ids or when ``num_held_out`` exceeds the pool.
    """
    ids = list(sequence_ids)
    if len(set(ids)) != len(ids):
        raise ValueError("sequence ids must be unique")
    if not 0 <= num_held_out <= len(ids):
        raise ValueError(f"num_held_out={num_held_out} does not fit a pool of {len(ids)} sequences")
    ranked = sorted(ids, key=lambda s: sequence_hash(s, split_seed))
    held = set(ranked[:num_held_out])
    return [s for s in ids if s not in held], [s for s in ids if s in held]


def held_out_mask(
    sequence_ids: Sequence[str], num_held_out: int = NUM_HELD_OUT, split_seed: int = SPLIT_SEED
) -> list[bool]:
    """True where a sequence is in the held-out split (same rule as :func:`split_sequences`)."""
    _, held = split_sequences(sequence_ids, num_held_out, split_seed)
    held_set = set(held)
    return [s in held_set for s in sequence_ids]


def pool_held_out(bench: Benchmark) -> torch.Tensor:
    """Held-out mask [N] of the pool frames: the DIAL §4.1 hash split, scaled to the pool size (100 of 438)."""
    ids = bench.pool.frame_sequence_ids()
    n_held = held_out_count(len(set(ids)))
    mask = dict(zip(bench.pool.sequence_ids, held_out_mask(bench.pool.sequence_ids, n_held), strict=True))
    return torch.tensor([mask[s] for s in ids])


def grpo_held_out(bench: Benchmark) -> torch.Tensor:
    """The held-out mask of a pool's frames for GRPO (True: held out, False: RL-train) — :func:`pool_held_out`,
    which GRPO needs with scenes on both sides: a pool of one sequence (all held out) is a
    :class:`~dial_trl.data.DatasetError` naming the build, not an environment over no scenes."""
    held = pool_held_out(bench)
    if bool(held.all()) or not bool(held.any()):
        from dial_trl.data import DatasetError

        n = len(bench.pool.sequence_ids)
        raise DatasetError(
            f"the RFS pool of {bench.root} holds {n} sequence(s): GRPO needs at least 2, one held out and one to "
            "train on (build or convert a larger pool)"
        )
    return held


def rl_split(bench: Benchmark) -> torch.Tensor:
    """Deprecated name of :func:`grpo_held_out` (it returns the held-out mask, not a split)."""
    import warnings

    warnings.warn("rl_split is now grpo_held_out", DeprecationWarning, stacklevel=2)
    return grpo_held_out(bench)
