"""Fault injection and bad input for WOD-E2E conversion and submissions."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from dial_trl import keys
from dial_trl.data import SEQUENCES_FILE, load_frames
from dial_trl.wod.convert import ConvertOptions, convert_wod_e2e
from dial_trl.wod.synthetic import make_record, straight
from dial_trl.wod.tfrecord import TFRecordError, iter_records, masked_crc, write_records

ROOT = Path(__file__).resolve().parents[2]


def test_mixed_episode_lengths_convert(tmp_path):
    rated = [(straight(8), 9.0), (straight(8, y=3.5), 4.0)]
    recs = [make_record("one", 0, rated)] + [make_record("three", i, rated) for i in range(3)]
    write_records(tmp_path / "val.tfrecord", recs)
    stats = convert_wod_e2e(
        [tmp_path / "val.tfrecord"], tmp_path / "val", ConvertOptions(split="val", cameras=("FRONT",))
    )
    table = load_frames(tmp_path / "val")
    assert stats.frames_written == 4 and table.frames.batch_size[0] == 4
    assert table.frames[keys.RATER_MASK].tolist() == [[True, True, False]] * 4
    st = json.loads((tmp_path / "val" / "meta" / "stats.json").read_text())
    assert np.asarray(st[keys.STATE]["mean"]).shape == (6,)


def test_stale_index_is_never_reused_for_other_inputs(tmp_path):
    bad = tmp_path / "bad.tfrecord"
    write_records(bad, [make_record("x", 0, [])])  # val frame without raters: nothing survives
    with pytest.raises(ValueError, match="no frame survived"):
        convert_wod_e2e([bad], tmp_path / "val", ConvertOptions(split="val", cameras=("FRONT",)))
    assert (tmp_path / "val.parts" / "index.json").exists()
    good = [tmp_path / "a.tfrecord", tmp_path / "b.tfrecord"]
    rated = [(straight(8), 9.0)]
    write_records(good[0], [make_record("s1", i, rated) for i in range(6)])
    write_records(good[1], [make_record("s2", i, rated) for i in range(6)])
    stats = convert_wod_e2e(good, tmp_path / "val", ConvertOptions(split="val", cameras=("FRONT",)))
    assert stats.records == 12 and stats.frames_written == 12


def test_length_field_is_checked_against_the_file_and_garbage_payloads_are_located(tmp_path):
    import struct

    length = struct.pack("<Q", 2**40)
    (tmp_path / "huge.tfrecord").write_bytes(length + struct.pack("<I", masked_crc(length)) + b"abc")
    with pytest.raises(TFRecordError, match="truncated record at byte offset 0"):
        list(iter_records(tmp_path / "huge.tfrecord"))
    write_records(tmp_path / "g.tfrecord", [make_record("s", 0, []), b"\xff\xff\xff\xff garbage"])
    second = [o for o, _ in iter_records(tmp_path / "g.tfrecord")][1]
    with pytest.raises(TFRecordError, match=f"g.tfrecord: the record at byte offset {second} is not an E2EDFrame"):
        convert_wod_e2e([tmp_path / "g.tfrecord"], tmp_path / "out", ConvertOptions(cameras=("FRONT",)))


def test_a_shard_that_grows_while_it_is_read_is_refused_and_converts_once_complete(tmp_path, monkeypatch):
    """A shard still being written: 1 of 7 records was converted, exit 0, and a rerun then found the output
    'already holds a dataset'."""
    import dial_trl.wod.convert as convert_mod

    rated = [(straight(8), 9.0)]
    whole = tmp_path / "whole.tfrecord"
    write_records(whole, [make_record("s1", i, rated) for i in range(7)])
    data = whole.read_bytes()
    first_end = next(o for i, (o, _) in enumerate(iter_records(whole)) if i == 1)  # where record 2 starts
    shard = tmp_path / "val.tfrecord"
    shard.write_bytes(data[:first_end])  # the writer has flushed one record so far
    decode = convert_mod.decode_frame

    def decode_while_the_writer_goes_on(raw, path, offset):
        if shard.stat().st_size < len(data):
            with shard.open("ab") as f:
                f.write(data[first_end:])  # the other six records arrive while the converter reads
        return decode(raw, path, offset)

    monkeypatch.setattr(convert_mod, "decode_frame", decode_while_the_writer_goes_on)
    out = tmp_path / "val"
    with pytest.raises(ValueError, match="changed while it was read"):
        convert_wod_e2e([shard], out, ConvertOptions(split="val", cameras=("FRONT",)))
    assert not out.exists() and not (tmp_path / "val.parts" / "index.json").exists()
    monkeypatch.setattr(convert_mod, "decode_frame", decode)
    stats = convert_wod_e2e([shard], out, ConvertOptions(split="val", cameras=("FRONT",)))  # now complete
    assert stats.records == 7 and stats.frames_written == 7


def test_a_shard_that_grows_after_indexing_leaves_nothing_behind(tmp_path, monkeypatch):
    """The shard grows while its frames are read (after the index): the conversion is refused at its last check,
    and what it made of the old bytes goes with it — ``val.parts/`` and the merged ``val.tmp/`` (123 files of a
    real shard) were left behind. Only the input remains."""
    import dial_trl.wod.convert as convert_mod

    rated = [(straight(8), 9.0)]
    shard = tmp_path / "val.tfrecord"
    write_records(shard, [make_record(f"s{i}", j, rated) for i in range(3) for j in range(2)])
    merge = convert_mod._merge_parts

    def merge_while_the_writer_appends(done, root, options):
        merge(done, root, options)
        with shard.open("ab") as f:
            f.write(b"more bytes arriving")

    monkeypatch.setattr(convert_mod, "_merge_parts", merge_while_the_writer_appends)
    with pytest.raises(ValueError, match="changed while it was read"):
        convert_wod_e2e(
            [shard], tmp_path / "val", ConvertOptions(split="val", cameras=("FRONT",), sequences_per_part=1)
        )
    assert [p.name for p in tmp_path.iterdir()] == ["val.tfrecord"]


def test_a_shard_cut_off_before_indexing_ends_leaves_no_parts_folder(tmp_path):
    """A truncated shard (a download cut off) is refused while indexing; the empty ``val.parts/`` made for the
    index is not left behind."""
    shard = tmp_path / "val.tfrecord"
    write_records(shard, [make_record("s1", i, [(straight(8), 9.0)]) for i in range(2)])
    shard.write_bytes(shard.read_bytes()[:-7])
    with pytest.raises(TFRecordError):
        convert_wod_e2e([shard], tmp_path / "val", ConvertOptions(split="val", cameras=("FRONT",)))
    assert [p.name for p in tmp_path.iterdir()] == ["val.tfrecord"]


def test_parts_written_as_submitit_jobs_equal_the_ones_written_here(tmp_path):
    """tools/convert_wod_e2e.py --launcher submitit (submitit's local executor: each job a process of its own)
    writes the dataset the in-process conversion writes, frame for frame, and leaves no job folders behind."""
    pytest.importorskip("submitit")
    rated = [(straight(8), 9.0), (straight(8, y=3.5), 4.0)]
    recs = [make_record(f"s{k}", i, rated) for k in range(5) for i in range(2)]
    shard = tmp_path / "val.tfrecord"
    write_records(shard, recs)
    here = tmp_path / "here" / "val"
    convert_wod_e2e([shard], here, ConvertOptions(split="val", cameras=("FRONT",), sequences_per_part=1))
    jobs = tmp_path / "jobs" / "val"
    done = subprocess.run(
        [sys.executable, "tools/convert_wod_e2e.py", "--input", str(shard), "--out", str(jobs), "--cameras", "FRONT"]
        + ["--sequences_per_part", "1", "--launcher", "submitit", "--launcher.cluster", "local"]
        + ["--launcher.parts_per_job", "2", "--launcher.cpus_per_job", "1"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    a, b = load_frames(here).frames, load_frames(jobs).frames
    assert a.batch_size == b.batch_size and a.batch_size[0] == 10
    for key in (keys.STATE, keys.ACTION, keys.RATER_SCORES, keys.RATER_TRAJECTORIES, keys.INTENT):
        assert torch.equal(a[key], b[key]), key
    assert json.loads((here / "meta" / SEQUENCES_FILE).read_text()) == json.loads(
        (jobs / "meta" / SEQUENCES_FILE).read_text()
    )
    assert sorted(p.name for p in jobs.parent.iterdir()) == ["val"]  # no val.parts/ (nor its jobs/) left
