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
    with pytest.raises(CheckpointError, match="disk full.*previous checkpoint there is intact.*--run.resume true"):
        save_checkpoint(path, {"step": 2})
    # the first checkpoint of a run: there is nothing to resume, and the message said there was
    with pytest.raises(CheckpointError, match="no checkpoint there before") as err:
        save_checkpoint(tmp_path / "first" / "last.pt", {"step": 1})
    assert "--run.resume" not in str(err.value)
    monkeypatch.undo()
    assert load_checkpoint(path)["step"] == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["first", "last.pt"]


def test_a_checkpoint_with_flipped_bytes_is_refused_naming_the_damaged_member(tmp_path):
    """torch.load does not check the zip CRCs: two flipped bytes inside a tensor loaded silently as other numbers."""
    import zipfile

    path = tmp_path / "last.pt"
    save_checkpoint(path, {"model": {"w": torch.arange(4096, dtype=torch.float32)}, "step": 3})
    with zipfile.ZipFile(path) as z:
        member = next(i for i in z.infolist() if i.filename.endswith("/data/0"))
        # where the member's bytes start: after its local header (30 bytes + name + extra field)
        with open(path, "rb") as f:
            f.seek(member.header_offset + 26)
            name_len, extra_len = int.from_bytes(f.read(2), "little"), int.from_bytes(f.read(2), "little")
        start = member.header_offset + 30 + name_len + extra_len
    data = bytearray(path.read_bytes())
    data[start + 100] ^= 0xFF
    data[start + 101] ^= 0x0F
    path.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="data/0"):
        load_checkpoint(path)


@pytest.mark.parametrize("content", [b"x", b"", b"not a zip file at all, just text\n"])
def test_a_file_that_is_no_checkpoint_is_one_line_without_unsafe_advice(tmp_path, content):
    path = tmp_path / "last.pt"
    path.write_bytes(content)
    with pytest.raises(CheckpointError) as err:
        load_checkpoint(path)
    text = str(err.value)
    assert "weights_only" not in text and "\n" not in text and "not a checkpoint" in text


class Pickled:  # an object the weights-only reader refuses
    pass


def test_a_pickled_checkpoint_is_one_line_that_never_advises_loading_it(tmp_path):
    """A checkpoint holding pickled objects was refused in torch's words: several lines, ending in the advice to
    retry with weights_only=False (which would run the file's code)."""
    path = tmp_path / "pickled.pt"
    torch.save({"model": Pickled()}, path)
    with pytest.raises(CheckpointError) as err:
        load_checkpoint(path)
    text = str(err.value)
    assert "\n" not in text and "weights_only" not in text and "pickled Python objects" in text
    assert "Pickled" in text  # names what it found
