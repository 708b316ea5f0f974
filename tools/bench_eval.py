"""Benchmark the report's evaluations: one process in turn (as ``recipes/report.py --jobs 1``) against worker
processes side by side (``--jobs 2``: :func:`dial_trl.reproduce.tasks.warm_cache`), as a ratio in one run.

    python tools/bench_eval.py [--sft_checkpoint runs/sft/default/checkpoints/last.pt]
                               [--uncond_checkpoint runs/sft/default-uncond/checkpoints/last.pt]
                               [--n 16] [--frames 100] [--json reports/bench/eval.json]

The tasks are the report's own for the two SFT checkpoints on their benchmark's held-out frames: the scores of
``--n`` proposals per scene for the gt, pooled and unconditional strategies, the diversity metrics of both models
and the intent model's adherence at its four CFG weights. Each configuration starts from an empty cache and does
everything the report would: load the checkpoints, decode, score, store. ``1 process x T threads`` computes them in
turn in this process; ``W workers x 1 thread`` spawns the workers (their start-up counts) and waits for the last
entry. The values of the two are compared (max abs difference over every stored tensor and number: float round-off
of the different thread counts, nothing more).
"""

from __future__ import annotations

import dataclasses
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from dial_trl.runtime.threads import set_wait_policy  # noqa: E402

set_wait_policy()  # before torch loads, as recipes/report.py does: idle OpenMP threads sleep

from dial_trl.flow_time import NUM_STEPS  # noqa: E402
from dial_trl.runtime.config import option, parse_config  # noqa: E402


def max_difference(a, b) -> float:
    """Max abs difference between two cached values (tensors, numbers, nested dicts of them)."""
    import torch

    if isinstance(a, dict):
        if a.keys() != b.keys():
            raise SystemExit("[bench] the two configurations stored different fields")
        return max((max_difference(a[k], b[k]) for k in a), default=0.0)
    if isinstance(a, torch.Tensor):
        return float((a.double() - b.double()).abs().max()) if a.numel() else 0.0
    return abs(float(a) - float(b))


@dataclasses.dataclass
class EvalBenchConfig:
    """The evaluation tools/bench_eval.py times."""

    sft_checkpoint: str = option("runs/sft/default/checkpoints/last.pt", "the intent SFT checkpoint evaluated")
    uncond_checkpoint: str = option(
        "runs/sft/default-uncond/checkpoints/last.pt", "the ordinary SFT checkpoint evaluated"
    )
    n: int = option(16, "proposals per scene (a multiple of 8)", ge=8)
    frames: int = option(100, "held-out frames evaluated (at most the split)", ge=1)
    num_steps: int = option(NUM_STEPS, "ODE steps of every decode (DIAL §4.1)", ge=1)
    threads: int = option(2, "torch threads of the one-process configuration", ge=1)
    workers: int = option(2, "worker processes (1 thread each)", ge=1)
    json: str = option("", "also write the figures to this JSON file")

    def check(self) -> list[str]:
        return [f"--n {self.n}: must be a multiple of 8 (one share per intent)"] if self.n % 8 else []


def main(argv: list[str] | None = None) -> None:
    args = parse_config(EvalBenchConfig, argv, description=__doc__)
    for ckpt in (args.sft_checkpoint, args.uncond_checkpoint):
        if not Path(ckpt).exists():
            raise SystemExit(f"[bench] no checkpoint at {ckpt}: run the README main job first")

    from dial_trl.reproduce.cache import EvalCache
    from dial_trl.reproduce.tasks import EvalTask, warm_cache
    from dial_trl.runtime.datasets import checkpoint_benchmark
    from dial_trl.runtime.machine import describe_machine, machine_info
    from dial_trl.runtime.policy_io import policy_from_checkpoint
    from dial_trl.runtime.threads import configure_threads
    from dial_trl.splits import pool_held_out

    sft, uncond = Path(args.sft_checkpoint), Path(args.uncond_checkpoint)
    policy, payload = policy_from_checkpoint(sft)
    bench = checkpoint_benchmark(payload, tuple(policy.image_keys))
    pool = bench.pool.frames[pool_held_out(bench)][: args.frames]
    settings = {"bench": "tools/bench_eval.py", "scenes": pool.batch_size[0], "num_steps": args.num_steps}
    props = {**settings, "n": args.n}
    tasks = [
        EvalTask("proposals-pooled", sft, props),
        EvalTask("proposals-gt", sft, props),
        EvalTask("proposals-unconditional", uncond, props),
        EvalTask("adherence", sft, settings),
        EvalTask("diversity", sft, settings),
        EvalTask("diversity-null", uncond, settings),
    ]
    with tempfile.TemporaryDirectory(prefix="bench-eval-") as tmp:
        configure_threads(args.threads)
        one = EvalCache(Path(tmp) / "one")
        t0 = time.perf_counter()
        sequential = [t.get(one, None, pool) for t in tasks]
        t_one = time.perf_counter() - t0
        print(f"[bench] 1 process x {args.threads} threads: {t_one:.1f} s", flush=True)
        side = EvalCache(Path(tmp) / "side")
        t0 = time.perf_counter()
        warm_cache(tasks, side, pool, jobs=args.workers, threads=1)
        t_side = time.perf_counter() - t0
        print(f"[bench] {args.workers} workers x 1 thread: {t_side:.1f} s", flush=True)
        diff = max(max_difference(v, t.get(side, None, pool)) for t, v in zip(tasks, sequential, strict=True))
        if side.computed:
            raise SystemExit("[bench] the workers left entries to compute")
    one_name, side_name = f"1 process x {args.threads} threads", f"{args.workers} workers x 1 thread"
    print(
        f"\nevaluations of 2 SFT checkpoints ({len(tasks)} tasks, n = {args.n}, {pool.batch_size[0]} frames); "
        f"{describe_machine(machine_info())}"
    )
    print(f"{one_name:<24} {t_one:>8.1f} s  1.00x")
    print(f"{side_name:<24} {t_side:>8.1f} s  {t_one / t_side:.2f}x (speed-up); max |difference| {diff:.2e}")
    if args.json:
        from dial_trl.reproduce.benchmarking import make_record, result, write_record

        figures = [
            result(f"report evaluations, {one_name}", t_one, "s"),
            result(f"report evaluations, {side_name}", t_side, "s"),
            result(f"report evaluations, speed-up of {side_name}", t_one / t_side, "x"),
        ]
        write_record(args.json, make_record("eval", figures, vars(args), {"max_abs_difference": diff}))


if __name__ == "__main__":
    main()
