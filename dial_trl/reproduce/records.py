"""Experiment records: one compact JSON file per training run, committed, so that a report can be assembled from
them alone on any machine and an experiment can proceed in parts on different machines.

A record holds what the run was (its recipe, its resolved config, the commit and data it ran on, its CPU, thread
count and torch version, the sha256 of its checkpoints and of its SFT parent's), what it measured (its evaluation
curves on every pool split it scored, its training diagnostics per iteration) and, where the driver asked for it,
the per-scene scores of its checkpoints under every decode (:mod:`dial_trl.evaluation.decodes`). It also says what
makes it reproducible: a training at 1 thread on the same CPU family and code repeats bit for bit (CHANGELOG
2026-12-24); on another family or thread count it repeats only to float round-off, and then its checkpoint hash
differs.

Records are named ``<name>-<sha8>.json`` by the first 8 hex digits of their checkpoint's hash, so a retrained
run on another machine (another hash) sits beside the first instead of overwriting it, and a GRPO record names
its parent by hash: :func:`check_parents` refuses a set of records whose GRPO runs started from SFT models that
are not among them.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from dial_trl.files import durable_replace, file_sha256

__all__ = ["RecordError", "check_parents", "file_sha256", "make_record", "read_records", "write_record"]

RECORD_VERSION = 1
#: What a record's bit-exactness rests on (CHANGELOG 2026-12-24; reports/perf.md "The main job on the new lock").
BIT_EXACT = (
    "retraining with the record's command at 1 torch thread on the same CPU family (instruction set) and the same "
    "code gives the same checkpoint hash; other thread counts or CPU families agree to float round-off only"
)
#: Training diagnostics a record keeps per iteration (metrics.jsonl names).
TRAIN_KEYS = (
    "train/reward",
    "train/rfs",
    "train/kl_to_ref",
    "train/clip_fraction",
    "train/ratio_std",
    "train/grad_norm",
    "train/skipped",
)


class RecordError(ValueError):
    """A record, or a set of records, that a report cannot be assembled from (the message says why)."""


def _round(x: Any, digits: int = 6) -> Any:
    if isinstance(x, float):
        return round(x, digits)
    if isinstance(x, Mapping):
        return {k: _round(v, digits) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_round(v, digits) for v in x]
    return x


def curves(rows: Sequence[Mapping[str, Any]], prefix: str, names: Iterable[str]) -> dict[str, list]:
    """Columns ``{"iteration": [...], name: [...]}`` of the metrics rows that have ``<prefix><name>`` for the first
    name (evaluation rows for ``eval/``); a name a row lacks is None there."""
    names = list(names)
    picked = [r for r in rows if f"{prefix}{names[0]}" in r]
    out: dict[str, list] = {"iteration": [int(r["step"]) for r in picked]}
    for n in names:
        out[n] = [r.get(f"{prefix}{n}") for r in picked]
    return out


def make_record(
    *,
    name: str,
    kind: str,
    command: Sequence[str],
    config: Mapping[str, Any],
    commit: str,
    data_hash: str | None,
    machine: Mapping[str, Any],
    checkpoints: Mapping[str, str],
    rows: Sequence[Mapping[str, Any]],
    eval_names: Sequence[str],
    parent: Mapping[str, str] | None = None,
    decodes: Mapping[str, Any] | None = None,
    extra: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """A record (module doc). ``checkpoints``: role (``last``, ``selected``) → sha256; ``rows``: the run's
    metrics.jsonl rows; ``eval_names``: the ``eval/`` metrics kept as curves; ``parent``: ``{"name", "sha256"}``
    of the SFT checkpoint a GRPO run started from; ``decodes``: per checkpoint role and split, per decode, the
    per-scene scores; ``extra``: anything else the driver records (e.g. the arm and the setting)."""
    if kind not in ("sft", "grpo"):
        raise RecordError(f"kind must be 'sft' or 'grpo', got {kind!r}")
    if "last" not in checkpoints:
        raise RecordError(f"record {name}: the last checkpoint's hash is required")
    train = [r for r in rows if "train/reward" in r] if kind == "grpo" else []
    return _round(
        {
            "record_version": RECORD_VERSION,
            "name": name,
            "kind": kind,
            "command": list(command),
            "config": dict(config),
            "commit": commit,
            "data_hash": data_hash,
            "machine": dict(machine),
            "bit_exact": BIT_EXACT,
            "checkpoints": dict(checkpoints),
            "parent": dict(parent) if parent else None,
            "curves": curves(rows, "eval/", eval_names),
            "train": curves(train, "", TRAIN_KEYS) if train else None,
            "decodes": dict(decodes) if decodes else None,
            **(dict(extra) if extra else {}),
        }
    )


def record_path(folder: str | Path, record: Mapping[str, Any]) -> Path:
    return Path(folder) / f"{record['name']}-{record['checkpoints']['last'][:8]}.json"


def write_record(folder: str | Path, record: Mapping[str, Any]) -> Path:
    """Write ``record`` into ``folder`` (atomically, fsynced) and return its path."""
    path = record_path(folder, record)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(record, indent=1, sort_keys=True) + "\n")
    durable_replace(tmp, path)
    return path


def read_records(folder: str | Path) -> dict[str, dict[str, Any]]:
    """Every record in ``folder`` by its file stem; a file that is not a record of this version is a
    :class:`RecordError` naming it."""
    out = {}
    for path in sorted(Path(folder).glob("*.json")):
        try:
            rec = json.loads(path.read_text())
        except json.JSONDecodeError as err:
            raise RecordError(f"{path} is not JSON: {err}") from None
        if not isinstance(rec, dict) or rec.get("record_version") != RECORD_VERSION:
            raise RecordError(f"{path} is not a version-{RECORD_VERSION} record")
        out[path.stem] = rec
    return out


def check_parents(records: Mapping[str, Mapping[str, Any]]) -> None:
    """Every GRPO record's parent is an SFT record of the set (same name and checkpoint hash), and every record
    ran on the same data; else :class:`RecordError` listing the records that are not."""
    sft = {(r["name"], r["checkpoints"]["last"]) for r in records.values() if r["kind"] == "sft"}
    orphans = [
        stem
        for stem, r in records.items()
        if r["kind"] == "grpo" and (r["parent"] is None or (r["parent"]["name"], r["parent"]["sha256"]) not in sft)
    ]
    if orphans:
        raise RecordError(f"GRPO records whose SFT parent is not among the records: {', '.join(orphans)}")
    hashes = {r["data_hash"] for r in records.values()}
    if len(hashes) > 1:
        raise RecordError(f"the records ran on different data: {sorted(map(str, hashes))}")
