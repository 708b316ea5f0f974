"""The README's main job on the embedded default, stage by stage (17 to 23 minutes on 2 CPU cores from a fresh
clone, setup included, as timed in reports/perf.md).

    python recipes/main_job.py            # (via: bash tools/run.sh main)

1. build the default benchmark (datasets/highway_e2e; an intact build of the same version is reused, an older build
   of this project's there is replaced — never anything else) and render pool frames;
2. recipes/report.py --preset quick: SFT with intents and the ordinary-SFT baseline, then multi-intent GRPO, the
   random single-intent baseline and the plain Flow-GRPO control (same budget), best-of-K ceilings, DIAL's
   premise, diversity, adherence, the closed loop, training curves and a gallery, written to
   reports/quick/report.md (what the quick preset runs smaller than --preset full is listed at its top).

The speed benchmarks are one command of their own, `python tools/bench_all.py` (records in reports/bench/, the
table in docs/speed.md). Each stage is a separate process running a recipe or tool that can also be run on its own;
finished trainings are reused, so rerunning the job after an interruption continues where it stopped. The job stops
at the first failing stage and prints where every output went.
"""

from __future__ import annotations

from dial_trl.runtime.cli import interrupt_quietly  # isort: skip

interrupt_quietly("main_job")  # Ctrl-C while torch loads: one line, status 130 (dial_trl/runtime/cli.py)

import subprocess
import sys
import time
from pathlib import Path

from dial_trl.runtime.threads import set_wait_policy

set_wait_policy()  # every stage inherits it: idle OpenMP threads sleep (dial_trl/runtime/threads.py)

ROOT = Path(__file__).resolve().parents[1]
BENCH = "datasets/highway_e2e"
STAGES: list[tuple[str, list[str], str]] = [
    (
        "build the embedded default benchmark",
        [sys.executable, "tools/build_dataset.py", "--preset", "default", "--out", BENCH, "--overwrite"],
        f"{BENCH}/README.md",
    ),
    (
        "render pool frames",
        [
            sys.executable,
            "tools/show_frame.py",
            "--bench",
            BENCH,
            "--frames",
            "3",
            "10",
            "21",
            "40",
            "--out",
            "docs/pool_frames.png",
        ],
        "docs/pool_frames.png",
    ),
    (
        "SFT, GRPO (multi-intent, random single-intent, plain Flow-GRPO) and the evaluation report",
        [sys.executable, "recipes/report.py", "--preset", "quick"],
        "reports/quick/report.md, runs/sft/, runs/grpo/",
    ),
]


def main(argv: list[str] | None = None) -> None:
    import argparse

    argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter).parse_args(
        argv
    )  # --help (and nothing else) answers without starting any stage
    done: list[str] = []
    start = time.perf_counter()
    for name, cmd, outputs in STAGES:
        print(f"\n=== {name}: {' '.join(cmd[1:])}", flush=True)
        t0 = time.perf_counter()
        result = subprocess.run(cmd, cwd=ROOT)
        if result.returncode != 0:
            raise SystemExit(f"stage '{name}' failed with exit code {result.returncode}")
        done.append(f"{name}: {time.perf_counter() - t0:.0f} s -> {outputs}")
    print(f"\n=== main job finished in {(time.perf_counter() - start) / 60:.1f} min; outputs:")
    for line in done:
        print("  " + line)


if __name__ == "__main__":
    from dial_trl.runtime.cli import run_cli

    run_cli(main, "main_job")
