"""Build the embedded default benchmark (highway-env, WOD-E2E-shaped) as LeRobot datasets.

    python tools/build_dataset.py --preset default --out datasets/highway_e2e
    python tools/build_dataset.py --preset smoke --out /tmp/smoke_bench --workers 2
    python tools/build_dataset.py --properties datasets/highway_e2e     # print measured properties only

An existing build with the same content hash is reused; another one is never overwritten without --overwrite.
"""

from __future__ import annotations

from dial_trl.runtime.cli import interrupt_quietly  # isort: skip

interrupt_quietly("build_dataset")  # Ctrl-C while torch loads: one line, status 130 (dial_trl/runtime/cli.py)

import argparse
import json
import os
import sys
import time
from dataclasses import replace

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")
os.environ.setdefault("HF_HUB_OFFLINE", "1")


def main() -> None:
    from dial_trl.benchmark.build import PRESETS, BuildError, build_benchmark
    from dial_trl.benchmark.properties import measure_properties

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument(
        "--preset", choices=sorted(PRESETS), default="default", help="build preset (dial_trl.benchmark.build.PRESETS)"
    )
    p.add_argument("--out", default="datasets/highway_e2e", help="build directory")
    p.add_argument("--workers", type=int, default=None, help="worker processes (default: all cores)")
    p.add_argument("--seed", type=int, default=None, help="override the preset's seed")
    p.add_argument(
        "--train-sequences", type=int, default=None, help="override the preset's number of training sequences"
    )
    p.add_argument(
        "--pool-sequences", type=int, default=None, help="override the preset's number of RFS pool sequences"
    )
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace an existing build of another config (only ever a directory that is one of our "
        "builds: never a folder with other files, the working directory or the checkout)",
    )
    p.add_argument("--properties", metavar="DIR", help="only measure and print the properties of a build")
    args = p.parse_args()
    for flag, value, least in (
        ("--train-sequences", args.train_sequences, 1),
        ("--pool-sequences", args.pool_sequences, 2),  # a held-out split and an RL split
        ("--workers", args.workers, 1),
    ):
        if value is not None and value < least:
            p.error(f"{flag} {value}: must be at least {least}")
    if args.properties:
        if not os.path.isfile(os.path.join(args.properties, "benchmark.json")):
            p.error(f"--properties {args.properties} is not a benchmark build (no benchmark.json)")
        print(json.dumps(measure_properties(os.path.abspath(args.properties)), indent=1))
        return
    cfg = PRESETS[args.preset]
    if args.seed is not None:
        cfg = replace(cfg, seed=args.seed)
    if args.train_sequences is not None:
        cfg = replace(cfg, num_train_sequences=args.train_sequences)
    if args.pool_sequences is not None:
        cfg = replace(cfg, num_pool_sequences=args.pool_sequences)
    t0 = time.perf_counter()
    try:
        out = build_benchmark(args.out, cfg, workers=args.workers, overwrite=args.overwrite)
    except BuildError as err:
        sys.exit(f"error: {err}")
    meta = json.loads((out / "benchmark.json").read_text())
    print(json.dumps(meta["properties"], indent=1))
    print(f"benchmark at {out} ({time.perf_counter() - t0:.0f} s); card: {out / 'README.md'}")


if __name__ == "__main__":
    from dial_trl.runtime.cli import run_cli

    run_cli(main, "build_dataset")
