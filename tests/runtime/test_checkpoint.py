"""Fault injection and bad input for checkpoints: a full disk keeps the previous one."""

import pytest
import torch

from dial_trl.runtime.checkpoint import CheckpointError, load_checkpoint, save_checkpoint


def test_checkpoint_disk_full_says_so_and_keeps_the_previous_one(tmp_path, monkeypatch):
    path = tmp_path / "last.pt"
    save_checkpoint(path, {"step": 1})
    monkeypatch.setattr(
        torch,
        "save",
        lambda *a, **k: (_ for _ in ()).throw(RuntimeError("[enforce fail] basic_ios::clear: iostream error")),
    )
    with pytest.raises(CheckpointError, match="disk full"):
        save_checkpoint(path, {"step": 2})
    monkeypatch.undo()
    assert load_checkpoint(path)["step"] == 1
    assert [p.name for p in tmp_path.iterdir()] == ["last.pt"]
