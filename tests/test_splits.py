"""The deterministic 338/100 hash split (DIAL §4.1)."""

import hashlib
import random

import pytest

from dial_trl.splits import held_out_mask, split_sequences

POOL = [f"seq-{i:04d}" for i in range(438)]


def test_sizes_are_exact_for_the_paper_pool():
    rl, held = split_sequences(POOL)
    assert (len(rl), len(held)) == (338, 100)
    assert set(rl).isdisjoint(held) and set(rl) | set(held) == set(POOL)


def test_split_is_stable_and_independent_of_input_order():
    _, held = split_sequences(POOL)
    shuffled = POOL[:]
    random.Random(0).shuffle(shuffled)
    _, held2 = split_sequences(shuffled)
    assert set(held) == set(held2)


def test_split_follows_the_documented_hash():
    keyed = sorted(POOL, key=lambda s: hashlib.sha256(f"43:{s}".encode()).hexdigest())
    assert set(split_sequences(POOL)[1]) == set(keyed[:100])
    assert set(split_sequences(POOL, split_seed=7)[1]) != set(keyed[:100])


def test_mask_agrees_with_split():
    mask = held_out_mask(POOL)
    _, held = split_sequences(POOL)
    assert [s for s, m in zip(POOL, mask, strict=True) if m] == held


def test_bad_input():
    with pytest.raises(ValueError):
        split_sequences(["a", "a"], num_held_out=1)
    with pytest.raises(ValueError):
        split_sequences(["a"], num_held_out=2)


def test_grpo_refuses_a_pool_with_scenes_on_one_side_of_the_split_only():
    """A pool of one sequence is all held out: GRPO once built its environment over no scenes."""
    from types import SimpleNamespace

    import pytest

    from dial_trl.data import DatasetError
    from dial_trl.splits import grpo_held_out

    def bench(ids):
        frames = [s for s in ids for _ in range(3)]  # three frames per sequence
        pool = SimpleNamespace(sequence_ids=list(ids), frame_sequence_ids=lambda: frames)
        return SimpleNamespace(root="/data/b", pool=pool)

    with pytest.raises(DatasetError, match="holds 1 sequence.*at least 2"):
        grpo_held_out(bench(["only"]))
    held = grpo_held_out(bench(["a", "b"]))  # one held out, one to train on
    assert held.tolist().count(True) == 3 and held.tolist().count(False) == 3
    from dial_trl.splits import rl_split  # the former name, kept for a release

    with pytest.warns(DeprecationWarning, match="grpo_held_out"):
        assert rl_split(bench(["a", "b"])).tolist() == held.tolist()
