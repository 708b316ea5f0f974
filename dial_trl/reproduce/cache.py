"""An on-disk cache of evaluation results, keyed by the checkpoints' bytes and the evaluation settings.

Rewriting a report (a new table, a fixed caption) then costs seconds instead of re-decoding every model; a new or
retrained checkpoint has another hash and is evaluated afresh. Each entry ``<what>-<key hash>.pt`` has a small
JSON beside it recording the key and how long the evaluation took when it ran, so a report written from the cache
still shows what it cost. Writes are atomic: a killed writer leaves no entry, a damaged entry is recomputed.
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import torch

from dial_trl.files import atomic_write_text
from dial_trl.runtime.checkpoint import save_checkpoint


class EvalCache:
    """``get(what, checkpoints, settings, compute)`` returns the cached value or computes and stores it.

    Attributes: ``computed`` (evaluations this process ran rather than read back) and ``seconds`` (what the
    evaluations used so far cost when they ran, computed now or recorded).
    """

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        self._digests: dict[Path, str] = {}
        self.computed = 0
        self.seconds = 0.0

    def digest(self, ckpt: Path) -> str:
        """A short sha256 of the checkpoint's bytes (memoised per path)."""
        if ckpt not in self._digests:
            self._digests[ckpt] = hashlib.sha256(Path(ckpt).read_bytes()).hexdigest()[:16]
        return self._digests[ckpt]

    def key(self, what: str, ckpts: Sequence[Path], settings: Mapping[str, Any]) -> tuple[str, Path]:
        """(the entry's key as JSON, its file) for ``what`` of ``ckpts`` under ``settings``."""
        key = json.dumps({"what": what, "ckpts": [self.digest(c) for c in ckpts], **settings}, sort_keys=True)
        return key, self.root / f"{what}-{hashlib.sha256(key.encode()).hexdigest()[:20]}.pt"

    def has(self, what: str, ckpts: Sequence[Path], settings: Mapping[str, Any]) -> bool:
        """Whether an entry is stored (it may still turn out damaged when read; :meth:`get` then recomputes)."""
        return self.key(what, ckpts, settings)[1].exists()

    def get(self, what: str, ckpts: Sequence[Path], settings: Mapping[str, Any], compute: Callable[[], Any]) -> Any:
        key, path = self.key(what, ckpts, settings)
        stamp = path.with_suffix(".json")
        if path.exists():
            try:
                value = torch.load(path, weights_only=True)
                recorded = json.loads(stamp.read_text())["seconds"] if stamp.exists() else 0.0
            except Exception as err:  # a damaged entry (killed writer, disk trouble): drop it and recompute
                print(
                    f"[report] dropping damaged evaluation-cache entry {path.name} ({type(err).__name__}); "
                    "recomputing it"
                )
                path.unlink(missing_ok=True)
                stamp.unlink(missing_ok=True)
            else:
                self.seconds += recorded
                return value
        t0 = time.perf_counter()
        value = compute()
        seconds = time.perf_counter() - t0
        self.computed += 1
        self.seconds += seconds
        self.root.mkdir(parents=True, exist_ok=True)
        save_checkpoint(path, value)  # atomic: a kill mid-write leaves no entry
        atomic_write_text(stamp, json.dumps({"seconds": round(seconds, 2), "key": json.loads(key)}))
        return value
