"""Run a recipe as its own process, reusing a finished run and resuming an interrupted one (drivers such as
``recipes/report.py`` and ``recipes/main_job.py`` build on it).

A run is reused or resumed only if it was trained on the data now at ``data`` (same content hash): runs made from
an older or different build are never mixed into a report.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from dial_trl.checkpoint import load_checkpoint
from dial_trl.training import CHECKPOINT_DIR, LAST

RECIPES_DIR = Path(__file__).resolve().parents[1] / "recipes"


def dataset_hash(data: str | Path) -> str | None:
    """The content hash in ``<data>/benchmark.json`` (None when there is none)."""
    meta = Path(data) / "benchmark.json"
    return json.loads(meta.read_text()).get("content_hash") if meta.exists() else None


def run_recipe(
    script: str,
    run_dir: Path,
    args: Sequence[str],
    *,
    done: Callable[[dict[str, Any]], bool],
    data: str | Path,
    recipes_dir: Path = RECIPES_DIR,
) -> float:
    """Run ``recipes/<script>`` into ``run_dir`` unless its last checkpoint says it is ``done``; resume it if it
    was interrupted. Returns the seconds spent (0.0 when reused). Raises ``SystemExit`` with the way forward when
    the run was trained on other data than ``data`` holds now."""
    last = run_dir / CHECKPOINT_DIR / LAST
    if last.exists():
        payload = load_checkpoint(last)
        current = dataset_hash(data)
        if payload.get("dataset_hash") != current:
            raise SystemExit(
                f"[report] {run_dir} was trained on other data (content hash "
                f"{payload.get('dataset_hash')}) than {data} holds now ({current}): move {run_dir} "
                "away to retrain it, or use another --run_prefix"
            )
        if done(payload):
            print(f"[report] reusing finished run {run_dir}")
            return 0.0
    cmd = [sys.executable, str(recipes_dir / script), *args, "--run.dir", str(run_dir)]
    cmd += ["--run.resume", "true"] if last.exists() else []
    print("[report] $ " + " ".join([f"recipes/{script}", *cmd[2:]]), flush=True)
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True)
    return time.perf_counter() - t0
