"""dial_trl.files: atomic writes reach the disk before they replace the old file."""

import os

from dial_trl.files import atomic_write_text
from dial_trl.runtime.checkpoint import load_checkpoint, save_checkpoint


def record(monkeypatch):
    events = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd):
        events.append(("fsync", os.readlink(f"/proc/self/fd/{fd}")))
        real_fsync(fd)

    def replace(src, dst):
        events.append(("replace", str(dst)))
        real_replace(src, dst)

    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(os, "replace", replace)
    return events


def test_an_atomic_write_is_synced_before_the_rename_and_its_directory_after(tmp_path, monkeypatch):
    events = record(monkeypatch)
    atomic_write_text(tmp_path / "config.json", "{}")
    assert [e[0] for e in events] == ["fsync", "replace", "fsync"]
    assert ".config.json.tmp-" in events[0][1] and events[1][1] == str(tmp_path / "config.json")
    assert events[2][1] == str(tmp_path)
    assert (tmp_path / "config.json").read_text() == "{}"


def test_a_checkpoint_is_synced_before_the_rename(tmp_path, monkeypatch):
    events = record(monkeypatch)
    save_checkpoint(tmp_path / "last.pt", {"step": 3})
    assert [e[0] for e in events] == ["fsync", "replace", "fsync"] and ".last.pt.tmp-" in events[0][1]
    assert load_checkpoint(tmp_path / "last.pt")["step"] == 3
