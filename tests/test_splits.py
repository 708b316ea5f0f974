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


def test_a_test_split_takes_the_next_hashes_after_the_held_out_ones():
    """split_pool: the held-out split is split_sequences' own, the test split the next num_test sequences of the
    documented ranking, RL-train the rest; a pool too small for both is refused."""
    from dial_trl.splits import split_pool

    pool = [f"seq-{i:04d}" for i in range(1400)]
    keyed = sorted(pool, key=lambda s: hashlib.sha256(f"43:{s}".encode()).hexdigest())
    parts = split_pool(pool, num_held_out=100, num_test=300)
    assert set(parts["held_out"]) == set(keyed[:100]) == set(split_sequences(pool)[1])
    assert set(parts["test"]) == set(keyed[100:400])
    assert set(parts["rl_train"]) == set(keyed[400:])
    assert parts["test"] == [s for s in pool if s in set(parts["test"])]  # in input order
    assert split_pool(POOL)["test"] == [] and split_pool(POOL)["held_out"] == split_sequences(POOL)[1]
    with pytest.raises(ValueError, match="does not fit"):
        split_pool(pool[:10], num_held_out=5, num_test=6)


def test_pool_masks_read_the_test_split_from_the_build():
    from types import SimpleNamespace

    from dial_trl.splits import pool_split_masks, test_count

    ids = [f"v{i}" for i in range(40)]
    pool = SimpleNamespace(sequence_ids=ids, frame_sequence_ids=lambda: ids + ids[:3])  # 3 sequences, 2 frames
    bench = SimpleNamespace(pool=pool, meta={"config": {"pool_test_sequences": 8}}, root="b")
    masks = pool_split_masks(bench)
    assert test_count(bench) == 8 and int(masks["test"][:40].sum()) == 8
    total = masks["rl_train"].int() + masks["held_out"].int() + masks["test"].int()
    assert total.tolist() == [1] * 43  # every frame in exactly one split
    assert masks["test"][40:].tolist() == masks["test"][:3].tolist()  # a sequence's frames share its split
    assert test_count(SimpleNamespace(meta={})) == 0  # converted WOD-E2E builds: DIAL's two splits
