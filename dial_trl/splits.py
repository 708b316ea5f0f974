"""Deterministic RL-train / held-out split of the rater-labelled pool by a hash of ``sequence_id`` (DIAL §4.1).

DIAL splits the 438 RFS-labelled validation sequences into 338 for RL training and 100 held out, "by a
deterministic hash of sequence_id ... with split_seed=43". The paper does not publish the hash, so ours is:
rank every sequence by ``sha256(f"{split_seed}:{sequence_id}")`` and hold out the ``num_held_out`` lowest. The
sizes are exact for any pool (not a Bernoulli draw), the assignment depends only on the ids and the seed (not on
their order or on the machine), and it applies unchanged to real WOD-E2E ``context.name`` sequence ids.

A build may also set aside a **test split** (``BuildConfig.pool_test_sequences``, not in DIAL): the next
``num_test`` sequences of the same ranking, after the held-out ones. Then the held-out split is the *selection*
split (checkpoints are chosen on it, as DIAL §4.2 chooses its peak), the test split is read only for the
checkpoints so chosen, and RL trains on the rest. Without it (DIAL's setup, every preset but ``longtail-3split``)
nothing changes: the same two splits, the same sequences in each.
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


def split_pool(
    sequence_ids: Sequence[str], num_held_out: int = NUM_HELD_OUT, num_test: int = 0, split_seed: int = SPLIT_SEED
) -> dict[str, list[str]]:
    """``{"rl_train", "held_out", "test"}`` -> sequence ids, each sorted as in the input: the ``num_held_out``
    lowest hashes held out (the same as :func:`split_sequences`), the next ``num_test`` the test split, the rest
    RL-train. Raises ``ValueError`` on duplicate ids or splits larger than the pool."""
    ids = list(sequence_ids)
    if num_test < 0 or num_held_out + num_test > len(ids):
        raise ValueError(
            f"num_held_out={num_held_out} + num_test={num_test} does not fit a pool of {len(ids)} sequences"
        )
    _, held = split_sequences(ids, num_held_out, split_seed)
    rest = sorted((s for s in ids if s not in set(held)), key=lambda s: sequence_hash(s, split_seed))
    test = set(rest[:num_test])
    held_set = set(held)
    return {
        "rl_train": [s for s in ids if s not in held_set and s not in test],
        "held_out": [s for s in ids if s in held_set],
        "test": [s for s in ids if s in test],
    }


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


def test_count(bench: Benchmark) -> int:
    """Sequences of the build's test split (``BuildConfig.pool_test_sequences``; 0 for builds without one and for
    converted WOD-E2E data)."""
    config = bench.meta.get("config") or {}
    return int(config.get("pool_test_sequences", 0) or 0)


def pool_split_masks(bench: Benchmark) -> dict[str, torch.Tensor]:
    """Masks [N] of the pool frames: ``rl_train``, ``held_out`` (DIAL §4.1's 100; the selection split where the
    build has a test split) and ``test`` (all False without one); every frame is in exactly one."""
    ids = bench.pool.frame_sequence_ids()
    n_held = held_out_count(len(set(ids)))
    parts = split_pool(bench.pool.sequence_ids, n_held, test_count(bench))
    where = {s: name for name, seqs in parts.items() for s in seqs}
    return {name: torch.tensor([where[s] == name for s in ids], dtype=torch.bool) for name in parts}


def grpo_splits(bench: Benchmark) -> dict[str, torch.Tensor]:
    """:func:`pool_split_masks` for GRPO, which needs scenes to train on and held-out scenes to select on: a pool
    without either is a :class:`~dial_trl.data.DatasetError` naming the build, not an environment over no
    scenes."""
    masks = pool_split_masks(bench)
    if not bool(masks["rl_train"].any()) or not bool(masks["held_out"].any()):
        from dial_trl.data import DatasetError

        n = len(bench.pool.sequence_ids)
        raise DatasetError(
            f"the RFS pool of {bench.root} holds {n} sequence(s), {test_count(bench)} of them in its test split: "
            "GRPO needs at least one held out and one to train on (build or convert a larger pool)"
        )
    return masks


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
