"""Fault injection and bad input for the evaluation cache: a corrupt entry is recomputed."""

import torch


def test_corrupt_eval_cache_entry_is_dropped_and_recomputed(tmp_path):
    from dial_trl.reproduce.cache import EvalCache

    ckpt = tmp_path / "m.pt"
    ckpt.write_bytes(b"weights")
    cache = EvalCache(tmp_path / "cache")
    assert cache.get("x", [ckpt], {"a": 1}, lambda: {"v": torch.tensor(1.0)})["v"] == 1.0
    entry = next((tmp_path / "cache").glob("x-*.pt"))
    entry.write_bytes(b"\x80garbage")
    again = EvalCache(tmp_path / "cache")
    assert again.get("x", [ckpt], {"a": 1}, lambda: {"v": torch.tensor(2.0)})["v"] == 2.0
    assert again.computed == 1
    assert EvalCache(tmp_path / "cache").get("x", [ckpt], {"a": 1}, lambda: 1 / 0)["v"] == 2.0
