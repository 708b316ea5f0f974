"""Benchmark the flow actor: CPS sampling with path log-probs, and replay (forward + backward).

    python tools/bench_actor.py [--scenes 64] [--group 16] [--steps 10] [--repeats 3]

Prints trajectories/s for sampling K x B rollouts (prefix encoded once per scene), replay throughput, and the
FLOP/s each achieves against two references measured in the same run: a plain torch matmul of the flow head's
dominant shape (tokens x dim) @ (dim x 4 dim), and the workload's own matrix products — every mm / addmm / bmm it
dispatches, forward and backward, and the products inside its attention calls — each timed as a plain matmul of
the same shapes and layouts (``dial_trl.reproduce.flops``; "x its matmuls" = the time those products need alone over the
workload's time). FLOPs are counted by ``dial_trl.reproduce.flops`` (every matrix product at the dispatcher,
those inside the CPU attention kernels included, which PyTorch's flop counter before torch 2.15 counts as zero).
Both for the flow head's default ``exact`` kernels and, on the same model and rollouts, its ``fused`` ones
(``FlowPolicy.set_kernels``; the additive head has no such kernels).
"""

from __future__ import annotations

from dial_trl.runtime.threads import set_wait_policy  # isort: skip

set_wait_policy()  # before torch loads: OpenMP reads its wait policy once (dial_trl/runtime/threads.py)

import dataclasses
import time

import torch
from tensordict import TensorDict

from dial_trl import keys
from dial_trl.flow_time import NUM_STEPS
from dial_trl.policy.actor import IntentFlowActor
from dial_trl.policy.model import CONDITIONINGS, KERNELS, RECIPE_CONDITIONING, FlowPolicy
from dial_trl.policy.normalizer import Normalizer
from dial_trl.reproduce.benchmarking import make_record, result, write_record
from dial_trl.reproduce.flops import matmul_seconds, record_matmuls, total_flops
from dial_trl.runtime.config import option, parse_config


def timed(fn, repeats: int) -> float:
    fn()  # warm-up
    t0 = time.perf_counter()
    for _ in range(repeats):
        fn()
    return (time.perf_counter() - t0) / repeats


def measure(policy: FlowPolicy, b: int, args: ActorBenchConfig) -> tuple[dict, list[float]]:
    """Time sampling and replay of ``b`` scenes x K rollouts under each of the policy's kernels → ({kernel: (t_sample,
    t_replay, FLOPs sample, FLOPs replay, x its matmuls sample, x its matmuls replay)}, matmul reference readings)."""
    k = args.group
    actor = IntentFlowActor(policy, "cps", noise_level=0.5, num_steps=args.steps, share_prefix=True)
    scenes = TensorDict(
        {
            keys.STATE: torch.randn(b, 16, 6),
            keys.INIT_SPEED: torch.rand(b, 1) * 20,
            keys.ROUTE: torch.randint(0, 4, (b, 1)),
            keys.BEV: torch.randint(0, 256, (b, 3, 64, 64), dtype=torch.uint8),
        },
        batch_size=[b],
    )
    td = scenes.unsqueeze(1).expand(b, k).clone()
    td[keys.INTENT] = torch.arange(8).repeat_interleave(k // 8 if k >= 8 else 1)[:k].expand(b, k).unsqueeze(-1)
    sampled = None

    def sample():
        with torch.no_grad():
            return actor(td.clone())

    def replay():
        lp = actor.get_dist(sampled).log_prob(sampled[keys.ACTION])
        lp.sum().backward()
        policy.zero_grad(set_to_none=True)

    # A plain matmul with the flow head's dominant shape, (tokens x dim) @ (dim x 4 dim) for one flow step, timed
    # before and after every workload: its rate moves by up to 2x between processes on a shared machine, so the
    # ratios use the median of all those readings.
    a, w = torch.randn(b * k * keys.FUTURE_STEPS, args.dim), torch.randn(args.dim, 4 * args.dim)
    mm_rates = []

    def reference() -> None:
        mm_rates.append(2 * a.shape[0] * a.shape[1] * w.shape[1] / timed(lambda: a @ w, max(args.repeats, 10)))

    kernels = KERNELS if args.conditioning != "additive" else ("exact",)
    figures = {}
    reference()
    for kernel in kernels:
        policy.set_kernels(kernel)
        sampled = sample()
        # the kernels run the same products (FLOPs), in other memory layouts (their plain-matmul time)
        products = {name: record_matmuls(fn) for name, fn in (("sample", sample), ("replay", replay))}
        t_sample = timed(sample, args.repeats)
        reference()
        t_replay = timed(replay, args.repeats)
        reference()
        # each distinct product at least once and for at least 50 ms (after a warm-up call): a replay's ~160
        # products are ~50 distinct ones, so at 64 scenes this pass takes about as long as its matmuls do
        own = {name: matmul_seconds(calls) for name, calls in products.items()}
        counted = (total_flops(products["sample"]), total_flops(products["replay"]))
        figures[kernel] = (t_sample, t_replay, *counted, own["sample"] / t_sample, own["replay"] / t_replay)
    policy.set_kernels("exact")
    return figures, mm_rates


@dataclasses.dataclass
class ActorBenchConfig:
    """The sizes tools/bench_actor.py measures."""

    scenes: int = option(64, "scenes B per sampled batch", ge=1)
    also_scenes: tuple[int, ...] = option(
        (2,),
        "further batch sizes, each measured the same way (default: one replay minibatch of "
        "recipes/grpo_multi_intent.py, DIAL §4.1's batch of 4 scenes in 2 minibatches)",
    )
    group: int = option(16, "samples K per scene (DIAL §4.1: 16)", ge=1)
    steps: int = option(NUM_STEPS, "denoising steps N (DIAL §4.1)", ge=1)
    dim: int = option(128, "model width (the recipes' default, recipes/configuration_sft.py)", ge=1)
    conditioning: str = option(
        RECIPE_CONDITIONING, "flow-head conditioning (default: the one recipes/sft.py trains)", choices=CONDITIONINGS
    )
    repeats: int = option(3, "timed repeats of each workload (the median is printed)", ge=1)
    json: str = option("", "also write the figures to this JSON file (dial_trl.reproduce.benchmarking)")


def main(argv: list[str] | None = None) -> None:
    args = parse_config(ActorBenchConfig, argv, description=__doc__)
    torch.manual_seed(0)
    policy = FlowPolicy(Normalizer.identity(), dim=args.dim, conditioning=args.conditioning)
    print(
        f"flow actor benchmark: K={args.group} rollouts per scene, {args.steps} CPS steps, dim {args.dim}, "
        f"{sum(q.numel() for q in policy.parameters()) / 1e6:.2f} M params, {torch.get_num_threads()} threads"
    )
    results, details = [], {}
    for i, b in enumerate([args.scenes, *args.also_scenes]):
        figures, mm_rates = measure(policy, b, args)
        n, mm_flops = b * args.group, sorted(mm_rates)[len(mm_rates) // 2]
        print(f" B={b} scenes x K={args.group}:")
        for kernel, (t_sample, t_replay, f_sample, f_replay, own_sample, own_replay) in figures.items():
            print(
                f"  [{kernel}] sampling (with path log-prob): {t_sample * 1e3:8.1f} ms  {n / t_sample:9.0f} traj/s  "
                f"{f_sample / t_sample / 1e9:6.1f} GFLOP/s  ({f_sample / t_sample / mm_flops:.2f}x matmul, "
                f"{own_sample:.2f}x its matmuls)"
            )
            print(
                f"  [{kernel}] replay forward + backward    : {t_replay * 1e3:8.1f} ms  {n / t_replay:9.0f} traj/s  "
                f"{f_replay / t_replay / 1e9:6.1f} GFLOP/s  ({f_replay / t_replay / mm_flops:.2f}x matmul, "
                f"{own_replay:.2f}x its matmuls)"
            )
        print(
            f"  plain matmul ({n * keys.FUTURE_STEPS}, {args.dim}) @ ({args.dim}, {4 * args.dim}): "
            f"{mm_flops / 1e9:6.1f} GFLOP/s (reference: median of {len(mm_rates)} readings, "
            f"{min(mm_rates) / 1e9:.1f} to {max(mm_rates) / 1e9:.1f})"
        )
        if "fused" in figures:
            print(f"  replay time, fused / exact kernels: {figures['fused'][1] / figures['exact'][1]:.3f}x")
        shape = f"{b} x K = {args.group}, {args.steps} CPS steps"
        t_sample, t_replay, f_sample, f_replay, own_sample, own_replay = figures["exact"]
        if i == 0:  # the benchmark's main shape: the figures under the names earlier records used
            results += [
                result(f"sampling with path log-prob, {shape}", n / t_sample, "traj/s"),
                result("sampling FLOP/s / matmul FLOP/s", f_sample / t_sample / mm_flops, "x"),
                result("sampling FLOP/s / its own matmuls' FLOP/s", own_sample, "x"),
                result(f"replay forward + backward, {shape}", n / t_replay, "traj/s"),
                result("replay FLOP/s / matmul FLOP/s", f_replay / t_replay / mm_flops, "x"),
                result("replay FLOP/s / its own matmuls' FLOP/s", own_replay, "x"),
            ]
            if "fused" in figures:
                ft_sample, ft_replay, _, _, _, fown_replay = figures["fused"]
                results += [
                    result("sampling, fused kernels", n / ft_sample, "traj/s"),
                    result("replay forward + backward, fused kernels", n / ft_replay, "traj/s"),
                    result("replay FLOP/s / matmul FLOP/s, fused kernels", f_replay / ft_replay / mm_flops, "x"),
                    result("replay FLOP/s / its own matmuls' FLOP/s, fused kernels", fown_replay, "x"),
                    result("replay time, fused / exact kernels", ft_replay / t_replay, "x"),
                ]
            results.append(result("plain matmul of the head's shape", mm_flops / 1e9, "GFLOP/s"))
        else:
            results += [
                result(f"replay forward + backward, {shape}", n / t_replay, "traj/s"),
                result(f"replay FLOP/s / matmul FLOP/s, {b} scenes", f_replay / t_replay / mm_flops, "x"),
                result(f"replay FLOP/s / its own matmuls' FLOP/s, {b} scenes", own_replay, "x"),
            ]
        details[f"matmul_gflops_readings_{b}_scenes"] = [r / 1e9 for r in mm_rates]
    if args.json:
        write_record(args.json, make_record("actor", results, vars(args), details))


if __name__ == "__main__":
    main()
