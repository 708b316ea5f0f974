"""Throughput of the default model on one device and precision: SFT steps/s and GRPO iterations.

    python tools/bench_device.py --device cpu                      # this machine's CPU, fp32
    python tools/bench_device.py --device cuda --precision bf16    # a GPU (tools/gpu_check.sh runs both)
    python tools/bench_device.py --device cuda --scenes 4 32 --json reports/bench/device-cuda-bf16.json

Synthetic frames and scenes of the real shapes (no dataset needed): the default FlowPolicy (dim 128), SFT at
batch 64 with AdamW, and GRPO iterations (collect with CPS 10 steps + 2 minibatch updates with the k3 reference)
at K = 16 for each ``--scenes`` count. CUDA timings synchronise before reading the clock. Prints one table and
optionally writes JSON with the machine it ran on.
"""

from __future__ import annotations

from dial_trl.runtime.threads import set_wait_policy  # isort: skip

set_wait_policy()  # before torch loads: OpenMP reads its wait policy once (dial_trl/runtime/threads.py)

import dataclasses
import time

import torch
from tensordict import TensorDict

from dial_trl import keys
from dial_trl.collectors.multi_intent import MultiIntentCollector
from dial_trl.envs.scene_bandit import SceneBanditEnv
from dial_trl.envs.synthetic import synthetic_scenes
from dial_trl.flow_time import NUM_STEPS
from dial_trl.objectives.flow_matching import FlowMatchingLoss
from dial_trl.objectives.grpo import KL_COEF, MultiIntentGRPOLoss
from dial_trl.policy.actor import IntentFlowActor
from dial_trl.policy.model import KERNELS, RECIPE_CONDITIONING, FlowPolicy
from dial_trl.policy.normalizer import Normalizer
from dial_trl.precision import PRECISIONS
from dial_trl.reproduce.benchmarking import make_record, result, write_record
from dial_trl.runtime.config import option, parse_config
from dial_trl.runtime.distributed import resolve_device
from dial_trl.runtime.machine import describe_machine, machine_info


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def timed(fn, device: torch.device, warmup: int, seconds: float) -> float:
    """Calls per second of ``fn`` for about ``seconds`` after ``warmup`` calls."""
    for _ in range(warmup):
        fn()
    _sync(device)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds or n < 2:
        fn()
        n += 1
    _sync(device)
    return n / (time.perf_counter() - t0)


def sft_rate(device: torch.device, precision: str, seconds: float, *, kernels: str = "exact") -> float:
    b = 64
    frames = TensorDict(
        {
            keys.STATE: torch.randn(b, 16, 6),
            keys.INIT_SPEED: torch.rand(b, 1) * 15,
            keys.ROUTE: torch.randint(0, 4, (b, 1)),
            keys.ACTION: torch.randn(b, 20, 2) * 5,
            keys.BEV: torch.randint(0, 256, (b, 3, 64, 64), dtype=torch.uint8),
            keys.INTENT: torch.randint(0, 8, (b, 1)),
        },
        batch_size=[b],
    ).to(device)
    policy = FlowPolicy(Normalizer.identity(), conditioning=RECIPE_CONDITIONING).to(device)
    policy.set_precision(precision).set_kernels(kernels)
    loss_fn = FlowMatchingLoss(policy)
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-4)

    def step() -> None:
        out = loss_fn(frames)
        opt.zero_grad(set_to_none=True)
        (out["loss_flow"] + out["loss_intent"]).backward()
        opt.step()

    return timed(step, device, 3, seconds)


def grpo_rate(device: torch.device, precision: str, scenes: int, seconds: float, *, kernels: str = "exact") -> float:
    pool = synthetic_scenes(max(2 * scenes, 8), speed_range=(4.0, 14.0), rater_scores=torch.tensor([9.0, 6.0, 3.0]))
    policy = FlowPolicy(Normalizer.identity(), conditioning=RECIPE_CONDITIONING).to(device)
    policy.set_precision(precision).set_kernels(kernels)
    env = SceneBanditEnv(pool, scenes, 16, device=device)
    actor = IntentFlowActor(policy, "cps", noise_level=0.5, num_steps=NUM_STEPS, share_prefix=True)
    collector = MultiIntentCollector(env, actor, "multi", samples_per_intent=2, seed=0)
    loss_fn = MultiIntentGRPOLoss(actor, kl_to_ref_coeff=KL_COEF)
    opt = torch.optim.Adam(policy.parameters(), lr=1e-5)

    def iteration() -> None:
        batch = collector.next()
        batch.set(keys.REWARD, batch.get(("next", keys.REWARD)).squeeze(-1))
        for mb in torch.randperm(scenes).chunk(2):
            out = loss_fn(batch[mb.to(batch.device)])
            opt.zero_grad(set_to_none=True)
            (out["loss_objective"] + out["loss_kl_to_ref"]).backward()
            opt.step()

    return timed(iteration, device, 2, seconds)


@dataclasses.dataclass
class DeviceBenchConfig:
    """The workload and precision tools/bench_device.py times."""

    device: str = option("cpu", "where to run (auto: cuda when available)", choices=("cpu", "cuda", "auto"))
    precision: str = option("fp32", "fp32 or bf16 autocast (dial_trl.precision)", choices=PRECISIONS)
    scenes: tuple[int, ...] = option((4, 32), "GRPO scene groups per iteration", ge=1)
    seconds: float = option(10.0, "measured seconds per figure (after warm-up)", gt=0)
    threads: int = option(0, "torch CPU threads (0: torch's default)", ge=0)
    kernels: str = option("exact", "flow-head kernels (FlowPolicy.set_kernels)", choices=KERNELS)
    json: str = option("", "also write the figures to this JSON file")


def main(argv: list[str] | None = None) -> None:
    args = parse_config(DeviceBenchConfig, argv, description=__doc__)
    if args.threads:
        torch.set_num_threads(args.threads)
    device = resolve_device(args.device)
    torch.manual_seed(0)
    sft = sft_rate(device, args.precision, args.seconds, kernels=args.kernels)
    rows = [{"what": "SFT steps/s (batch 64)", "value": sft, "unit": "steps/s"}]
    for s in args.scenes:
        rate = grpo_rate(device, args.precision, s, args.seconds, kernels=args.kernels)
        rows.append({"what": f"GRPO iterations/s (K = 16 x {s} scenes)", "value": rate, "unit": "it/s"})
        rows.append({"what": f"GRPO trajectories/s (K = 16 x {s} scenes)", "value": rate * 16 * s, "unit": "traj/s"})
    machine = machine_info()
    print(f"{device.type}, {args.precision}, {args.kernels} kernels; {describe_machine(machine)}")
    for r in rows:
        print(f"  {r['what']:<44} {r['value']:>10.2f}")
    if args.json:
        results = [result(r["what"], r["value"], r["unit"]) for r in rows]
        details = {"device": str(device), "precision": args.precision, "kernels": args.kernels}
        name = f"device-{device.type}-{args.precision}" + ("-fused" if args.kernels == "fused" else "")
        write_record(args.json, make_record(name, results, vars(args), details))


if __name__ == "__main__":
    main()
