"""The README's main job on the embedded default, stage by stage.

    python recipes/main_job.py            # (via: bash tools/run.sh main)

Stages grow with the project: build the default benchmark → SFT → multi-intent GRPO → evaluation report. Each
stage is a separate process running a recipe or tool that can also be run on its own; the job stops at the
first failing stage and prints where every output went.
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

STAGES: list[tuple[str, list[str]]] = [
    ("RFS metric benchmark", [sys.executable, "tools/bench_rfs.py"]),
]


def main() -> None:
    outputs: list[str] = []
    for name, cmd in STAGES:
        print(f"\n=== {name}: {' '.join(cmd[1:])}", flush=True)
        t0 = time.perf_counter()
        done = subprocess.run(cmd, cwd=ROOT)
        if done.returncode != 0:
            raise SystemExit(f"stage '{name}' failed with exit code {done.returncode}")
        outputs.append(f"{name}: done in {time.perf_counter() - t0:.0f} s")
    print("\n=== main job finished")
    for line in outputs:
        print("  " + line)


if __name__ == "__main__":
    main()
