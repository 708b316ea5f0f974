"""Benchmark SFT training steps under shared cores: torch threads x OpenMP wait policy x a CPU-bound neighbour.

    python tools/bench_threads.py [--seconds 8] [--json reports/bench/threads.json]

Each configuration runs in a fresh process (the OpenMP wait policy is read once, when torch loads): the default
SFT model and batch (dim 128, batch 64, synthetic frames of the real shapes) for ``--seconds`` after a warm-up,
alone, beside one and beside two neighbour processes that multiply matrices on one thread each for the whole
measurement. Prints
steps/s per configuration and each one's ratio to the idle speed of the same configuration, and the ratio of
every configuration to the project default (:mod:`dial_trl.runtime.threads`) measured idle in the same run.
"""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
import time

from dial_trl.runtime.config import option, parse_config

WORKER = r"""
import sys, time, os
threads, seconds = int(sys.argv[1]), float(sys.argv[2])
import torch
from tensordict import TensorDict
from dial_trl import keys
from dial_trl.objectives.flow_matching import FlowMatchingLoss
from dial_trl.policy.model import RECIPE_CONDITIONING, FlowPolicy
from dial_trl.policy.normalizer import Normalizer
torch.set_num_threads(threads)
torch.manual_seed(0)
b = 64
frames = TensorDict({keys.STATE: torch.randn(b, 16, 6), keys.INIT_SPEED: torch.rand(b, 1) * 15,
                     keys.ROUTE: torch.randint(0, 4, (b, 1)), keys.ACTION: torch.randn(b, 20, 2) * 5,
                     keys.BEV: torch.randint(0, 256, (b, 3, 64, 64), dtype=torch.uint8),
                     keys.INTENT: torch.randint(0, 8, (b, 1))}, batch_size=[b])
policy = FlowPolicy(Normalizer.identity(), conditioning=RECIPE_CONDITIONING)
loss_fn = FlowMatchingLoss(policy)
opt = torch.optim.AdamW(policy.parameters(), lr=1e-4)
def step():
    out = loss_fn(frames)
    loss = out["loss_flow"] + out["loss_intent"]
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()
for _ in range(5):
    step()
n, t0 = 0, time.perf_counter()
while time.perf_counter() - t0 < seconds:
    step()
    n += 1
print(n / (time.perf_counter() - t0))
"""

NEIGHBOUR = r"""
import torch, time
torch.set_num_threads(1)
a = torch.randn(256, 256)
while True:
    a = torch.tanh(a @ a)
"""


def run_config(threads: int, policy: str | None, neighbours: int, seconds: float) -> float:
    """Steps/s of one worker process with ``threads`` threads beside ``neighbours`` busy 1-thread processes."""
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_WAIT_POLICY", "OMP_NUM_THREADS")}
    if policy is not None:
        env["OMP_WAIT_POLICY"] = policy
    others = [
        subprocess.Popen([sys.executable, "-c", NEIGHBOUR], env={**env, "OMP_NUM_THREADS": "1"})
        for _ in range(neighbours)
    ]
    if others:
        time.sleep(1.5)  # let them import torch and start computing
    try:
        out = subprocess.run(
            [sys.executable, "-c", WORKER, str(threads), str(seconds)],
            env=env,
            capture_output=True,
            text=True,
            check=True,
        )
    finally:
        for other in others:
            other.kill()
            other.wait()
    return float(out.stdout.strip().splitlines()[-1])


@dataclasses.dataclass
class ThreadsBenchConfig:
    """The thread counts tools/bench_threads.py compares."""

    seconds: float = option(8.0, "measured seconds per configuration", gt=0)
    threads: tuple[int, ...] = option((1, 2), "torch thread counts to time", ge=1)
    json: str = option("", "also write the figures to this JSON file")


def main(argv: list[str] | None = None) -> None:
    from dial_trl.runtime.threads import DEFAULT_THREADS, DEFAULT_WAIT_POLICY

    args = parse_config(ThreadsBenchConfig, argv, description=__doc__)
    rows = []
    for threads in args.threads:
        for policy in (None, "PASSIVE"):
            idle = run_config(threads, policy, 0, args.seconds)
            shared = run_config(threads, policy, 1, args.seconds)
            crowded = run_config(threads, policy, 2, args.seconds)
            rows.append(
                {
                    "threads": threads,
                    "wait_policy": policy or "unset (libgomp default)",
                    "idle_steps_per_s": round(idle, 3),
                    "neighbour_steps_per_s": round(shared, 3),
                    "two_neighbours_steps_per_s": round(crowded, 3),
                    "neighbour_over_idle": round(shared / idle, 3),
                }
            )
    default = next(  # the project default, when it was among the configurations measured
        (r for r in rows if r["threads"] == DEFAULT_THREADS and r["wait_policy"] == DEFAULT_WAIT_POLICY), None
    )
    print(
        f"SFT steps/s (default model, batch 64), {os.cpu_count()} cores; default = {DEFAULT_THREADS} thread(s), "
        f"OMP_WAIT_POLICY={DEFAULT_WAIT_POLICY}"
    )
    print(
        f"{'threads':>7} {'wait policy':>26} {'idle':>7} {'beside 1':>9} {'beside 2':>9} {'beside 1/idle':>13} "
        f"{'idle/default idle':>17}"
    )
    for r in rows:
        r["idle_over_default_idle"] = round(r["idle_steps_per_s"] / default["idle_steps_per_s"], 3) if default else None
        vs_default = f"{r['idle_over_default_idle']:>17.2f}" if default else f"{'(not measured)':>17}"
        print(
            f"{r['threads']:>7} {r['wait_policy']:>26} {r['idle_steps_per_s']:>7.2f} "
            f"{r['neighbour_steps_per_s']:>9.2f} {r['two_neighbours_steps_per_s']:>9.2f} "
            f"{r['neighbour_over_idle']:>13.2f} {vs_default}"
        )
    if args.json:
        from dial_trl.reproduce.benchmarking import make_record, result, write_record

        results = []
        for r in rows:
            name = f"{r['threads']} thread(s), OMP_WAIT_POLICY {r['wait_policy']}"
            results += [
                result(f"SFT, {name}: idle", r["idle_steps_per_s"], "steps/s"),
                result(f"SFT, {name}: beside 1 neighbour / idle", r["neighbour_over_idle"], "x"),
            ]
        details = {"cpu_count": os.cpu_count(), "rows": rows}
        write_record(args.json, make_record("threads", results, vars(args), details))


if __name__ == "__main__":
    main()
