"""Benchmark GRPO with 1 and 2 processes on this machine (torchrun, and independent runs side by side): iterations/s
as ratios in one run.

    python tools/bench_distributed.py [--sft_checkpoint runs/sft/default/checkpoints/last.pt] [--iterations 12]
                                      [--json reports/bench/distributed.json]

Each configuration is a real ``recipes/grpo_multi_intent.py`` run (default model, K = 16, the checkpoint's own
benchmark) into a scratch directory, evaluated only at its start and end: 1 process with 1 thread (the baseline),
1 process with 2 threads, and ``torchrun`` with 2 processes of 1 thread each (the global batch of
``--scenes`` groups split over them), and two independent 1-thread runs side by side (what ``recipes/report.py
--jobs 2`` does; their iterations/s summed). Throughput is read from the run's own metrics: (N − 1) iterations over the
time between the first and the last iteration's rows, so neither start-up nor the evaluations count. Prints
iterations/s, trajectories/s and each configuration's ratio to the baseline, with the machine it ran on. On a
2-core machine the 2-process figure is bounded by the cores, not by the code: it says how much of the second
core the process group turns into work compared with a second intra-op thread.
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import tempfile
from pathlib import Path

from dial_trl.runtime.config import option, parse_config

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

CONFIGS = (  # (name, processes, threads per process, independent runs side by side)
    ("1 process x 1 thread", 1, 1, 1),
    ("1 process x 2 threads", 1, 2, 1),
    ("2 processes x 1 thread (torchrun)", 2, 1, 1),
    ("2 independent runs x 1 thread (side by side)", 1, 1, 2),
)


def iterations_per_s(run_dir: Path) -> float:
    """(N − 1) / (t_N − t_1) over the run's training rows (those with a reward)."""
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    times = [r["time_s"] for r in rows if "train/reward" in r]
    if len(times) < 2:
        raise SystemExit(f"[bench] {run_dir} logged {len(times)} training rows: use --iterations >= 3")
    return (len(times) - 1) / (times[-1] - times[0])


def run(
    checkpoint: str, processes: int, threads: int, args: DistributedBenchConfig, out: Path, lanes: int = 1
) -> float:
    """Iterations/s of one run (``processes`` > 1: under torchrun), summed over ``lanes`` independent runs
    started together (1: a single run)."""
    outs = [out] if lanes == 1 else [out.with_name(f"{out.name}-lane{i}") for i in range(lanes)]
    live = [
        subprocess.Popen(
            command(checkpoint, processes, threads, args, o),
            cwd=ROOT,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        for o in outs
    ]
    for proc in live:
        _, err = proc.communicate()
        if proc.returncode:
            raise SystemExit(
                f"[bench] the GRPO recipe ({processes} process(es), {lanes} run(s)) failed:\n{err[-2000:]}"
            )
    return sum(iterations_per_s(o) for o in outs)


def command(checkpoint: str, processes: int, threads: int, args: DistributedBenchConfig, out: Path) -> list[str]:
    recipe = [
        "recipes/grpo_multi_intent.py",
        "--init.sft_checkpoint",
        checkpoint,
        "--optim.iterations",
        str(args.iterations),
        "--eval.every",
        str(10 * args.iterations),
        "--groups.scenes_per_batch",
        str(args.scenes),
        "--run.threads",
        str(threads),
        "--run.wandb",
        "false",
        "--run.device",
        "cpu",
        "--run.dir",
        str(out),
    ]
    launch = [sys.executable]
    if processes > 1:
        launch += ["-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={processes}"]
    return [*launch, *recipe]


@dataclasses.dataclass
class DistributedBenchConfig:
    """The workload tools/bench_distributed.py times."""

    sft_checkpoint: str = option("runs/sft/default/checkpoints/last.pt", "the SFT checkpoint GRPO starts from")
    iterations: int = option(12, "GRPO iterations per configuration", ge=2)
    scenes: int = option(4, "scene groups per iteration (global; K = 16 each)", ge=2)
    json: str = option("", "also write the figures to this JSON file")


def main(argv: list[str] | None = None) -> None:
    args = parse_config(DistributedBenchConfig, argv, description=__doc__)
    if not Path(args.sft_checkpoint).exists():
        raise SystemExit(f"[bench] no SFT checkpoint at {args.sft_checkpoint}: run the README main job first")
    from dial_trl.runtime.machine import describe_machine, machine_info

    results = []
    with tempfile.TemporaryDirectory(prefix="bench-distributed-") as tmp:
        for i, (name, procs, threads, lanes) in enumerate(CONFIGS):
            rate = run(args.sft_checkpoint, procs, threads, args, Path(tmp) / str(i), lanes)
            results.append({"config": name, "processes": procs * lanes, "threads": threads, "iterations_per_s": rate})
            print(f"[bench] {name}: {rate:.3f} iterations/s", flush=True)
    base = results[0]["iterations_per_s"]
    machine = machine_info()
    print(f"\nGRPO, K = 16 x {args.scenes} scenes, {args.iterations} iterations; {describe_machine(machine)}")
    print(f"{'configuration':<46} {'it/s':>7} {'traj/s':>8} {'vs 1x1':>7}")
    for r in results:
        r["trajectories_per_s"] = r["iterations_per_s"] * 16 * args.scenes
        r["ratio"] = r["iterations_per_s"] / base
        print(f"{r['config']:<46} {r['iterations_per_s']:>7.3f} {r['trajectories_per_s']:>8.1f} {r['ratio']:>6.2f}x")
    if args.json:
        from dial_trl.reproduce.benchmarking import make_record, result, write_record

        figures = [result(f"GRPO, {r['config']}", r["iterations_per_s"], "it/s") for r in results]
        figures += [result(f"GRPO, {r['config']} / {results[0]['config']}", r["ratio"], "x") for r in results[1:]]
        details = {"scenes": args.scenes, "configs": results}
        write_record(args.json, make_record("distributed", figures, vars(args), details))


if __name__ == "__main__":
    main()
