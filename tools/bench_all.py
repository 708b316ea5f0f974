"""Run every speed benchmark, each in a fresh process, and print one table with the machine it ran on.

    python tools/bench_all.py                                  # all of them -> reports/bench/<name>.json
    python tools/bench_all.py --only rfs actor grpo            # some of them
    python tools/bench_all.py --readme docs/speed.md           # also rewrite the table in docs/speed.md
    python tools/bench_all.py --quick --out /tmp/bench         # seconds: tiny sizes, to check the wiring

The benchmarks (``tools/bench_<name>.py``; each also runs on its own and documents its figures):

- ``rfs``: the vectorised RFS against a per-frame NumPy loop on the same data;
- ``actor``: CPS sampling with path log-probs and replay forward + backward, as FLOP/s against a plain matmul of
  the flow head's dominant shape and against the workload's own matrix products timed as plain matmuls;
- ``grpo``: one GRPO iteration through env + collector + loss against the same computation as a plain PyTorch
  loop (the TorchRL overhead);
- ``device``: SFT steps/s and GRPO iterations/s of the default model on this machine's CPU;
- ``threads``: SFT steps/s idle and beside a CPU-bound neighbour, per thread count and OpenMP wait policy;
- ``distributed``: GRPO iterations/s with 1 and 2 processes under ``torchrun`` (needs an SFT checkpoint:
  ``--sft_checkpoint``; skipped, and said so, when there is none);
- ``eval``: the report's evaluations of the two SFT checkpoints in one process against worker processes side by
  side (needs ``--sft_checkpoint`` and ``--uncond_checkpoint``; skipped, and said so, without them);
- ``encoders``: one training step per camera backbone and training mode at WOD-E2E image sizes, seconds and peak
  memory, against the small CNN;
- ``vla``: one SFT step and one GRPO replay of the tiny SmolVLA and of SmolVLA at its released size (random
  weights), seconds and peak memory, against the default flow policy (needs the ``[vla]`` extra; the released size
  about 12 GB of memory and a few minutes on 2 CPU cores).

Every figure that compares is a ratio against a baseline measured in the same process or run. Run it on an idle
machine: a neighbour process changes every number (``tools/bench_threads.py`` shows by how much). Each record is
written to ``<out>/<name>.json`` (:mod:`dial_trl.reproduce.benchmarking`), the table to ``<out>/README.md``;
``--readme``
replaces the table between the ``<!-- bench:begin -->`` / ``<!-- bench:end -->`` markers of that file.
"""

from __future__ import annotations

import dataclasses
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from dial_trl.reproduce.benchmarking import read_record, replace_block, results_table  # noqa: E402
from dial_trl.runtime.config import option, parse_config

#: name -> (arguments of a full run, arguments of a --quick run)
BENCHMARKS: dict[str, tuple[list[str], list[str]]] = {
    "rfs": ([], ["--frames", "256", "--loop_frames", "16", "--repeats", "1"]),
    "actor": (
        [],
        ["--scenes", "2", "--also_scenes", "1", "--group", "8", "--steps", "2", "--dim", "32", "--repeats", "1"],
    ),
    "grpo": ([], ["--iterations", "1", "--scenes", "2", "--steps", "2", "--dim", "32"]),
    "device": (["--device", "cpu", "--seconds", "10"], ["--device", "cpu", "--seconds", "0.5", "--scenes", "1"]),
    "threads": (["--seconds", "8"], ["--seconds", "0.5", "--threads", "1"]),
    "distributed": (["--iterations", "12"], ["--iterations", "3", "--scenes", "2"]),
    "eval": ([], ["--frames", "4", "--n", "8", "--num_steps", "2"]),
    "encoders": (
        [],
        ["--image", "64", "--images", "2", "--steps", "1", "--only", "tiny_cnn", "resnet18-frozen-cached"],
    ),
    "vla": ([], ["--quick"]),
}
#: benchmarks that measure trained checkpoints: name -> the options that pass them
NEEDS_CHECKPOINTS = {"distributed": ("sft_checkpoint",), "eval": ("sft_checkpoint", "uncond_checkpoint")}


def stored(out: Path) -> list[dict]:
    """The records under ``out``, in :data:`BENCHMARKS` order (those of earlier runs included: each names its
    machine, and the table says so when they differ)."""
    order = {name: i for i, name in enumerate(BENCHMARKS)}
    records = []
    for path in sorted(out.glob("*.json")):
        try:
            records.append(read_record(path))
        except (ValueError, KeyError) as err:
            print(f"[bench_all] ignoring {path}: {err}", file=sys.stderr)
    return sorted(records, key=lambda r: (order.get(r["benchmark"].split("-")[0], len(order)), r["benchmark"]))


@dataclasses.dataclass
class BenchAllConfig:
    """Which benchmarks tools/bench_all.py runs, and where their records go."""

    only: tuple[str, ...] = option((), "run these (default: all)", choices=tuple(BENCHMARKS))
    out: Path = option(Path("reports/bench"), "where the JSON records are written")
    quick: bool = option(False, "tiny sizes: checks the wiring, the figures mean nothing")
    sft_checkpoint: str = option("runs/sft/default/checkpoints/last.pt", "for 'distributed' and 'eval'")
    uncond_checkpoint: str = option("runs/sft/default-uncond/checkpoints/last.pt", "ordinary SFT, for 'eval'")
    readme: Path | None = option(None, "rewrite the table between this file's markers")


def main(argv: list[str] | None = None) -> int:
    args = parse_config(BenchAllConfig, argv, description=__doc__)
    names = args.only or list(BENCHMARKS)
    skipped = []
    for name in names:
        full, quick = BENCHMARKS[name]
        extra = list(quick if args.quick else full)
        if name in NEEDS_CHECKPOINTS:
            paths = {f: getattr(args, f) for f in NEEDS_CHECKPOINTS[name]}
            missing = [p for p in paths.values() if not Path(p).exists()]
            if missing:
                skipped.append(f"{name} (no checkpoint at {', '.join(missing)})")
                print(f"[bench_all] skipping {name}: no checkpoint at {', '.join(missing)}", flush=True)
                continue
            extra += [a for f, p in paths.items() for a in ("--" + f, p)]
        out = args.out / f"{name}.json"
        out.unlink(missing_ok=True)  # a failed benchmark must not leave an old record to be read as new
        cmd = [sys.executable, str(ROOT / "tools" / f"bench_{name}.py"), *extra, "--json", str(out)]
        print(f"[bench_all] {name}: {' '.join(cmd[1:])}", flush=True)
        t0 = time.perf_counter()
        done = subprocess.run(cmd, cwd=ROOT)
        if done.returncode or not out.exists():
            print(f"[bench_all] {name} failed (exit {done.returncode})", file=sys.stderr)
            return done.returncode or 1
        read_record(out)  # it wrote a well-formed record
        print(f"[bench_all] {name} done in {time.perf_counter() - t0:.0f} s\n", flush=True)
    table = results_table(stored(args.out))
    if skipped:
        table += "\nSkipped: " + "; ".join(skipped) + "."
    if args.quick:
        table += "\n(--quick: tiny sizes, the figures say nothing about speed.)"
    print(table)
    (args.out / "README.md").write_text(
        "# Benchmark records\n\nEvery `*.json` here, as `python tools/bench_all.py` tabulates them (the last run: "
        f"`{' '.join(['python tools/bench_all.py', *(argv if argv is not None else sys.argv[1:])])}`).\n\n{table}\n"
    )
    if args.readme is not None:
        args.readme.write_text(replace_block(args.readme.read_text(), table))
        print(f"[bench_all] rewrote the table in {args.readme}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
