"""TFRecord framing (dial_trl/wod/tfrecord.py) against the published CRC32C check value and the framing by hand."""

import struct

import pytest

from dial_trl.wod.tfrecord import (
    TFRecordError,
    crc32c,
    crc32c_python,
    iter_records,
    masked_crc,
    read_record_at,
    write_records,
)


def test_crc32c_matches_the_published_check_value():
    # CRC-32C (Castagnoli) of b"123456789" is 0xE3069283 (RFC 3720, the standard check value)
    assert crc32c_python(b"123456789") == 0xE3069283 == crc32c(b"123456789")
    assert crc32c_python(b"") == 0
    c = crc32c(b"abc")
    assert masked_crc(b"abc") == ((((c >> 15) | (c << 17)) & 0xFFFFFFFF) + 0xA282EAD8) & 0xFFFFFFFF


def test_records_round_trip_with_the_framing_written_out_and_damage_is_named(tmp_path):
    path = tmp_path / "x.tfrecord"
    write_records(path, [b"first", b"second record"])
    raw = path.read_bytes()
    length = struct.pack("<Q", 5)
    assert raw[:16] == length + struct.pack("<I", masked_crc(length)) + b"first"[:4]
    records = list(iter_records(path))
    assert [r for _, r in records] == [b"first", b"second record"]
    assert read_record_at(path, records[1][0]) == b"second record"
    damaged = bytearray(raw)
    damaged[12] ^= 0xFF  # a byte of the first record's data
    path.write_bytes(bytes(damaged))
    with pytest.raises(TFRecordError, match="offset 0"):
        list(iter_records(path))
