"""Build the embedded default benchmark (highway-env, WOD-E2E-shaped) as LeRobot datasets.

    python tools/build_dataset.py --preset default --out datasets/highway_e2e
    python tools/build_dataset.py --preset smoke --out /tmp/smoke_bench --workers 2
    python tools/build_dataset.py --properties datasets/highway_e2e     # print measured properties only

An existing build with the same content hash is reused; another one is never overwritten without --overwrite.
"""

from __future__ import annotations

from dial_trl.runtime.cli import interrupt_quietly  # isort: skip

interrupt_quietly("build_dataset")  # Ctrl-C while torch loads: one line, status 130 (dial_trl/runtime/cli.py)

import dataclasses
import json
import os
import sys
import time
from dataclasses import replace

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

from dial_trl.benchmark.build import PRESETS  # noqa: E402  (after the environment: the builder loads pygame)
from dial_trl.runtime.config import option, parse_config  # noqa: E402


@dataclasses.dataclass
class BuildDatasetConfig:
    """Which benchmark tools/build_dataset.py builds, and where."""

    preset: str = option("default", "build preset (dial_trl.benchmark.build.PRESETS)", choices=sorted(PRESETS))
    out: str = option("datasets/highway_e2e", "build directory")
    workers: int | None = option(None, "worker processes (default: all cores)", ge=1)
    seed: int | None = option(None, "override the preset's seed")
    train_sequences: int | None = option(None, "override the preset's number of training sequences", ge=1)
    pool_sequences: int | None = option(
        None, "override the preset's number of RFS pool sequences (a held-out split and an RL split)", ge=2
    )
    overwrite: bool = option(
        False,
        "replace an existing build of another config (only ever a directory that is one of our builds: never a "
        "folder with other files, the working directory or the checkout)",
    )
    properties: str | None = option(None, "only measure and print the properties of this build directory")

    def check(self) -> list[str]:
        if self.properties and not os.path.isfile(os.path.join(self.properties, "benchmark.json")):
            return [f"--properties {self.properties} is not a benchmark build (no benchmark.json)"]
        return []


def main(argv: list[str] | None = None) -> None:
    from dial_trl.benchmark.build import BuildError, build_benchmark
    from dial_trl.benchmark.properties import measure_properties

    args = parse_config(BuildDatasetConfig, argv, description=__doc__)
    if args.properties:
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
