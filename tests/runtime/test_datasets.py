"""Fault injection and bad input for the data a run trains on: verified by hash, never rebuilt silently."""

import json

import pytest

from dial_trl.data import META_FILE, DatasetError
from dial_trl.runtime.datasets import ensure_benchmark


def test_checkpoint_dataset_is_verified_by_hash_never_rebuilt(tmp_path, smoke_benchmark):
    gone = tmp_path / "gone"
    with pytest.raises(DatasetError, match="is gone.*same content hash abc"):
        ensure_benchmark(gone, "smoke", expect_hash="abc")
    assert not gone.exists()
    with pytest.raises(DatasetError, match="other data"):
        ensure_benchmark(smoke_benchmark, expect_hash="abc")
    found = json.loads((smoke_benchmark / META_FILE).read_text())["content_hash"]
    assert ensure_benchmark(smoke_benchmark, expect_hash=found).meta["content_hash"] == found
