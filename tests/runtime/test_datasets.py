"""Fault injection and bad input for the data a run trains on: verified by hash, never rebuilt silently."""

import json
import re

import pytest

from dial_trl.data import META_FILE, DatasetError
from dial_trl.runtime.config import leaves
from dial_trl.runtime.datasets import ensure_benchmark
from recipes import grpo_multi_intent, sft


def test_checkpoint_dataset_is_verified_by_hash_never_rebuilt(tmp_path, smoke_benchmark):
    gone = tmp_path / "gone"
    with pytest.raises(DatasetError, match="is gone.*same content hash abc"):
        ensure_benchmark(gone, "smoke", expect_hash="abc")
    assert not gone.exists()
    with pytest.raises(DatasetError, match="other data"):
        ensure_benchmark(smoke_benchmark, expect_hash="abc")
    found = json.loads((smoke_benchmark / META_FILE).read_text())["content_hash"]
    assert ensure_benchmark(smoke_benchmark, expect_hash=found).meta["content_hash"] == found


def test_a_relative_dataset_path_from_another_directory_is_not_called_gone(tmp_path, monkeypatch):
    """A run started in one directory and resumed from another looked up its relative dataset path from there and
    said the data was gone; it now says the path is relative and where it looked."""
    monkeypatch.chdir(tmp_path)
    with pytest.raises(DatasetError, match=r"is not under .* \(a relative path") as err:
        ensure_benchmark("datasets/highway_e2e", "smoke", expect_hash="abc")
    assert "gone" not in str(err.value)


def test_a_missing_dataset_names_flags_the_recipes_have(tmp_path):
    """The hint names only options that exist: --data.dataset (SFT) and --init.dataset (GRPO)."""
    with pytest.raises(DatasetError) as err:
        ensure_benchmark(tmp_path / "gone", "smoke", expect_hash="abc")
    flags = set(re.findall(r"--[a-z_.]+", str(err.value))) - {"--preset", "--out"}  # the build tool's
    options = {f"--{name}" for cls in (sft.SFTConfig, grpo_multi_intent.GRPOConfig) for name, _, _ in leaves(cls())}
    assert flags and flags <= options, flags - options


def test_a_data_file_edited_after_the_build_is_named_at_load(tmp_path, smoke_benchmark):
    """Loading checked only the config content hash: a pool parquet file edited after SFT trained GRPO on other
    rewards (the per-file sha256 list in benchmark.json was never read at load)."""
    import shutil

    copy = tmp_path / "bench"
    shutil.copytree(smoke_benchmark, copy)
    ensure_benchmark(copy, build_missing=False)  # intact: loads
    target = sorted((copy / "rfs_pool").rglob("*.parquet"))[0]
    data = bytearray(target.read_bytes())
    data[len(data) // 2] ^= 0x01
    target.write_bytes(bytes(data))
    with pytest.raises(DatasetError, match=re.escape(str(target.relative_to(copy)))):
        ensure_benchmark(copy, build_missing=False)


def test_evaluations_read_their_data_through_the_verifying_loader(tmp_path, smoke_benchmark):
    """tools/premise.py, tools/adherence.py and the report's evaluations read the benchmark with the plain loader:
    rc 0 on a pool edited after training, which GRPO refuses. checkpoint_benchmark verifies as training does, and
    no evaluation module or tool calls the plain loader any more."""
    import ast
    import shutil
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    readers = [
        "dial_trl/reproduce/suite.py",
        "dial_trl/reproduce/premise.py",
        "tools/adherence.py",
        "tools/bench_eval.py",
        "tools/profile_pipeline.py",
        "recipes/decisive.py",
    ]
    plain = [
        name
        for name in readers
        for node in ast.walk(ast.parse((root / name).read_text()))
        if isinstance(node, ast.Call) and getattr(node.func, "id", getattr(node.func, "attr", "")) == "load_benchmark"
    ]
    assert plain == []

    from dial_trl.runtime.datasets import checkpoint_benchmark

    copy = tmp_path / "bench"
    shutil.copytree(smoke_benchmark, copy)
    found = json.loads((copy / META_FILE).read_text())["content_hash"]
    payload = {"kind": "sft", "config": {"data": {"dataset": str(copy)}}, "dataset_hash": found}
    assert checkpoint_benchmark(payload).meta["content_hash"] == found
    with pytest.raises(DatasetError, match="other data"):
        checkpoint_benchmark({**payload, "dataset_hash": "0123456789abcdef"})
    target = sorted((copy / "rfs_pool").rglob("*.parquet"))[0]
    data = bytearray(target.read_bytes())
    data[len(data) // 2] ^= 0x01  # still a readable parquet file: only the manifest can tell
    target.write_bytes(bytes(data))
    with pytest.raises(DatasetError, match="differ from what the build wrote"):
        checkpoint_benchmark(payload)


def test_evaluation_cache_keys_change_with_any_data_file(tmp_path, smoke_benchmark):
    """The evaluation cache keyed its entries on the build's version and content hash only: a build without a
    manifest (converted or older data), edited after its first evaluation, was served the entries of the data it
    held before. Its key now carries a fingerprint of every data file as the files are now: equal for equal bytes
    (here checked against sha256 computed in the test), another one after a one-byte edit."""
    import hashlib
    import shutil

    from dial_trl.data import load_benchmark
    from dial_trl.runtime.datasets import benchmark_key

    copy = tmp_path / "bench"
    shutil.copytree(smoke_benchmark, copy)
    meta = json.loads((copy / META_FILE).read_text())
    meta.pop("files")  # a build without a manifest: nothing refuses an edit at load
    (copy / META_FILE).write_text(json.dumps(meta))
    by_hand = {
        str(f.relative_to(copy)): hashlib.sha256(f.read_bytes()).hexdigest()
        for sub in ("train", "rfs_pool")
        for f in sorted((copy / sub).rglob("*"))
        if f.is_file()
    }
    before = benchmark_key(load_benchmark(copy))
    assert before[:2] == [meta.get("benchmark_version"), meta["content_hash"]]
    assert before[2] == hashlib.sha256(json.dumps(by_hand, sort_keys=True).encode()).hexdigest()[:16]
    assert benchmark_key(load_benchmark(copy)) == before  # the same bytes: the same entries
    target = sorted((copy / "rfs_pool").rglob("*.parquet"))[0]
    data = bytearray(target.read_bytes())
    data[len(data) // 2] ^= 0x01
    target.write_bytes(bytes(data))
    after = benchmark_key(load_benchmark(copy))
    assert after[:2] == before[:2] and after[2] != before[2]
