"""dial_trl.files: atomic writes reach the disk before they replace the old file."""

import os

import pytest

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


def test_a_directory_is_published_once_whole_or_not_at_all(tmp_path):
    from dial_trl.files import publish_directory

    calls = []

    def write(d):
        calls.append(d)
        (d / "part").write_text("1")
        (d / "done").write_text("ok")

    target = tmp_path / "out" / "dir"
    assert publish_directory(target, write, done="done") == target
    assert (target / "part").read_text() == "1" and len(calls) == 1
    publish_directory(target, write, done="done")
    assert len(calls) == 1  # finished already: not written again

    def fail(d):
        (d / "part").write_text("half")
        raise RuntimeError("write failed")

    other = tmp_path / "out" / "other"
    with pytest.raises(RuntimeError, match="write failed"):
        publish_directory(other, fail, done="done")
    assert not other.exists() and sorted(p.name for p in (tmp_path / "out").iterdir()) == ["dir"]


def test_of_two_writers_of_one_directory_the_first_rename_wins(tmp_path):
    from dial_trl.files import publish_directory

    target = tmp_path / "dir"

    def racing(d):  # another process finishes the same directory while this one writes its copy
        target.mkdir()
        (target / "done").write_text("theirs")
        (d / "done").write_text("mine")

    assert publish_directory(target, racing, done="done") == target
    assert (target / "done").read_text() == "theirs"
    assert [p.name for p in tmp_path.iterdir()] == ["dir"]  # this one's copy is gone
