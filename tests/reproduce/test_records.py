"""Experiment records (dial_trl/reproduce/records.py)."""

import json

import pytest

from dial_trl.reproduce.records import (
    RecordError,
    check_parents,
    curves,
    make_record,
    read_records,
    record_path,
    write_record,
)

ROWS = [
    {"step": 0, "eval/rfs/held_out": 6.0, "eval/rfs/rl_train": 5.5},
    {"step": 1, "train/reward": 0.5, "train/rfs": 6.1, "train/kl_to_ref": 0.0},
    {"step": 2, "train/reward": 0.7, "train/rfs": 6.2, "train/kl_to_ref": 0.1},
    {"step": 2, "eval/rfs/held_out": 6.25, "eval/rfs/rl_train": 5.75},
]


def _record(name="multi-s0", kind="grpo", last="ab" * 32, parent=("sft-intent-s0", "cd" * 32), data="h1"):
    return make_record(
        name=name,
        kind=kind,
        command=["python", "recipes/grpo_multi_intent.py"],
        config={"seed": 0},
        commit="abc1234",
        data_hash=data,
        machine={"cpu": "x"},
        checkpoints={"last": last},
        rows=ROWS,
        eval_names=("rfs/held_out", "rfs/rl_train", "rfs/test"),
        parent={"name": parent[0], "sha256": parent[1]} if parent else None,
    )


def test_a_record_keeps_the_curves_and_the_training_diagnostics():
    rec = _record()
    assert rec["curves"] == {
        "iteration": [0, 2],
        "rfs/held_out": [6.0, 6.25],
        "rfs/rl_train": [5.5, 5.75],
        "rfs/test": [None, None],
    }
    assert rec["train"]["iteration"] == [1, 2] and rec["train"]["train/reward"] == [0.5, 0.7]
    assert rec["train"]["train/clip_fraction"] == [None, None]  # not logged by these rows
    assert curves(ROWS, "train/", ["rfs"]) == {"iteration": [1, 2], "rfs": [6.1, 6.2]}
    assert "1 torch thread" in rec["bit_exact"]


def test_records_round_trip_and_are_named_by_their_checkpoint(tmp_path):
    rec = _record()
    path = write_record(tmp_path, rec)
    assert path == record_path(tmp_path, rec) == tmp_path / f"multi-s0-{'ab' * 4}.json"
    assert read_records(tmp_path) == {path.stem: json.loads(json.dumps(rec))}
    (tmp_path / "stray.json").write_text("{}")
    with pytest.raises(RecordError, match="stray.json"):
        read_records(tmp_path)


def test_a_grpo_record_needs_its_sft_parent_among_the_records():
    sft = _record(name="sft-intent-s0", kind="sft", last="cd" * 32, parent=None)
    check_parents({"a": sft, "b": _record()})
    with pytest.raises(RecordError, match="b"):
        check_parents({"a": sft, "b": _record(parent=("sft-intent-s0", "ee" * 32))})  # another training of it
    with pytest.raises(RecordError, match="different data"):
        check_parents({"a": sft, "b": _record(data="h2")})
    with pytest.raises(RecordError, match="kind"):
        _record(kind="ppo")
