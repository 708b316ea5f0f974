"""W&B logging (issue #15): every step reaches the offline run's history, WANDB_MODE is honoured, the run id
survives a resume. The offline ``.wandb`` file is read back with a small reader of its LevelDB-style log format,
written here (records are ``wandb_internal_pb2.Record`` protobufs)."""

import json
import struct
from pathlib import Path

import pytest

from dial_trl.training import MetricLogger


def read_wandb_records(path: Path) -> list:
    """Every ``Record`` of a ``run-*.wandb`` file: a 7-byte header (":W&B", 0xBEE1, a version byte), then 32 KiB
    blocks of chunks, each ``crc32 | length (uint16) | type`` (1 full, 2 first, 3 middle, 4 last)."""
    from wandb.proto import wandb_internal_pb2 as pb

    data = path.read_bytes()
    ident, magic, version = struct.unpack("<4sHB", data[:7])
    assert (ident, magic) == (b":W&B", 0xBEE1) and version in (0, 1)
    block, pos, raw, buf = 32768, 7, [], b""
    while pos + 7 <= len(data):
        left = block - pos % block
        if left < 7:
            pos += left
            continue
        _, length, kind = struct.unpack("<IHB", data[pos:pos + 7])
        if kind == 0:  # zero padding to the end of the block
            pos += left
            continue
        chunk, pos = data[pos + 7:pos + 7 + length], pos + 7 + length
        if kind == 1:
            raw.append(chunk)
        elif kind == 2:
            buf = chunk
        elif kind == 3:
            buf += chunk
        elif kind == 4:
            raw.append(buf + chunk)
    out = []
    for r in raw:
        rec = pb.Record()
        rec.ParseFromString(r)
        out.append(rec)
    return out


def history_rows(run_dir: Path) -> list[dict]:
    rows = []
    for f in sorted(run_dir.glob("wandb/offline-run-*/run-*.wandb")):
        for rec in read_wandb_records(f):
            if rec.WhichOneof("record_type") == "history":
                rows.append({(i.key or "/".join(i.nested_key)): json.loads(i.value_json) for i in rec.history.item})
    return rows


def test_offline_history_has_every_logged_step(tmp_path, monkeypatch):
    monkeypatch.setenv("WANDB_MODE", "offline")
    log = MetricLogger(tmp_path, "t", {"lr": 1e-3}, use_wandb=True)
    assert log.mode == "offline"
    for step in range(1, 8):
        log.log(step, {"losses/flow": 1.0 / step, "charts/lr": 0.1 * step})
    log.log(7, {"eval/rfs": 8.5})
    log.close(summary={"final/rfs": 8.5})
    rows = history_rows(tmp_path)
    flow = [r for r in rows if "losses/flow" in r]
    assert [r["losses/flow"] for r in flow] == pytest.approx([1.0 / s for s in range(1, 8)])
    assert [r["losses/step"] for r in flow] == list(range(1, 8))
    assert any(r.get("eval/rfs") == 8.5 for r in rows)
    assert len((tmp_path / "metrics.jsonl").read_text().splitlines()) == 8


def test_wandb_mode_online_is_honoured_and_the_id_is_kept(tmp_path, monkeypatch):
    import torchrl.record.loggers as loggers

    made = []

    class Recorder:
        def __init__(self, **kwargs):
            made.append(kwargs)

    monkeypatch.setattr(loggers, "WandbLogger", Recorder)
    monkeypatch.setenv("WANDB_MODE", "online")
    log = MetricLogger(tmp_path, "t", {}, project="p", entity="team", group="g", tags=("a", "b"))
    assert log.mode == "online" and made[-1]["offline"] is False
    assert (made[-1]["project"], made[-1]["entity"], made[-1]["group"], made[-1]["tags"]) == ("p", "team", "g",
                                                                                               ["a", "b"])
    monkeypatch.delenv("WANDB_MODE")
    MetricLogger(tmp_path, "t", {})
    assert made[-1]["offline"] is True and made[-1]["id"] == made[0]["id"]  # a resume continues the same run
    monkeypatch.setenv("WANDB_MODE", "disabled")
    assert MetricLogger(tmp_path, "t", {}).wandb is None
