"""TFRecord framing without TensorFlow: read, index and write records with masked CRC32C checks.

Each record is ``uint64 length | uint32 masked_crc32c(length) | data | uint32 masked_crc32c(data)`` (little
endian), with ``masked(c) = ((c >> 15) | (c << 17)) + 0xa282ead8 (mod 2^32)``. A bad CRC or a truncated record is a
:class:`TFRecordError` naming the file and the byte offset of the record.
"""

from __future__ import annotations

import os
import struct
from collections.abc import Iterator
from pathlib import Path

try:  # C implementation when available (real WOD-E2E shards are GBs)
    import google_crc32c

    def crc32c(data: bytes) -> int:
        return google_crc32c.value(data)

except ImportError:  # pragma: no cover - exercised where google-crc32c is missing
    crc32c = None  # type: ignore[assignment]

_MASK_DELTA = 0xA282EAD8
_TABLE: list[int] = []


def crc32c_python(data: bytes) -> int:
    """Table-driven CRC32C (Castagnoli, reflected polynomial 0x82F63B78); the reference for the C version."""
    if not _TABLE:
        for i in range(256):
            c = i
            for _ in range(8):
                c = (c >> 1) ^ 0x82F63B78 if c & 1 else c >> 1
            _TABLE.append(c)
    crc = 0xFFFFFFFF
    for b in data:
        crc = _TABLE[(crc ^ b) & 0xFF] ^ (crc >> 8)
    return crc ^ 0xFFFFFFFF


if crc32c is None:  # pragma: no cover
    crc32c = crc32c_python


def masked_crc(data: bytes) -> int:
    c = crc32c(data)
    return (((c >> 15) | (c << 17)) + _MASK_DELTA) & 0xFFFFFFFF


class TFRecordError(ValueError):
    """A TFRecord file is corrupt or truncated."""


def iter_records(path: str | Path, verify: bool = True) -> Iterator[tuple[int, bytes]]:
    """Yield ``(byte_offset, data)`` for every record of a file, checking both CRCs when ``verify``."""
    path = Path(path)
    with path.open("rb") as f:
        while True:
            offset = f.tell()
            header = f.read(12)
            if not header:
                return
            yield offset, _read_record(f, path, offset, header, verify)


def read_record_at(path: str | Path, offset: int, verify: bool = True) -> bytes:
    """The record starting at ``offset`` (from :func:`iter_records` / an index)."""
    path = Path(path)
    with path.open("rb") as f:
        f.seek(offset)
        return _read_record(f, path, offset, f.read(12), verify)


def _read_record(f, path: Path, offset: int, header: bytes, verify: bool) -> bytes:  # noqa: ANN001
    if len(header) < 12:
        raise TFRecordError(f"{path}: truncated record header at byte offset {offset}")
    (length,) = struct.unpack("<Q", header[:8])
    (length_crc,) = struct.unpack("<I", header[8:12])
    if verify and masked_crc(header[:8]) != length_crc:
        raise TFRecordError(f"{path}: length CRC mismatch at byte offset {offset}")
    size = os.fstat(f.fileno()).st_size
    if offset + 12 + length + 4 > size:  # checked before reading: a damaged length must not allocate 2^40 bytes
        raise TFRecordError(
            f"{path}: truncated record at byte offset {offset} (length field {length}, but the "
            f"file has {size - offset - 12} bytes after the header)"
        )
    data = f.read(length)
    footer = f.read(4)
    if len(data) < length or len(footer) < 4:
        raise TFRecordError(f"{path}: truncated record at byte offset {offset} ({len(data)} of {length} bytes)")
    if verify and masked_crc(data) != struct.unpack("<I", footer)[0]:
        raise TFRecordError(f"{path}: data CRC mismatch at byte offset {offset}")
    return data


def write_records(path: str | Path, records: list[bytes]) -> None:
    """Write records with valid framing (for tests and synthetic data)."""
    with Path(path).open("wb") as f:
        for data in records:
            length = struct.pack("<Q", len(data))
            f.write(length + struct.pack("<I", masked_crc(length)) + data + struct.pack("<I", masked_crc(data)))
