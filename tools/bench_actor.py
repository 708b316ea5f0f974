"""Benchmark the flow actor: CPS sampling with path log-probs, and replay (forward + backward).

    python tools/bench_actor.py [--scenes 64] [--group 16] [--steps 10] [--repeats 3]

Prints trajectories/s for sampling K x B rollouts (prefix encoded once per scene), replay throughput, and the
FLOP/s each achieves (counted with torch.utils.flop_counter) against a plain torch matmul of the flow head's
shapes measured in the same run — for the flow head's default ``exact`` kernels and, on the same model and
rollouts, its ``fused`` ones (``FlowPolicy.set_kernels``; the additive head has no such kernels).
"""

from __future__ import annotations

from dial_trl.threads import set_wait_policy  # isort: skip

set_wait_policy()  # before torch loads: OpenMP reads its wait policy once (dial_trl/threads.py)

import argparse
import time

import torch
from tensordict import TensorDict
from torch.utils.flop_counter import FlopCounterMode

from dial_trl import keys
from dial_trl.benchmarking import make_record, result, write_record
from dial_trl.policy.actor import IntentFlowActor
from dial_trl.policy.model import CONDITIONINGS, KERNELS, RECIPE_CONDITIONING, FlowPolicy
from dial_trl.policy.normalizer import Normalizer


def timed(fn, repeats: int) -> float:
    fn()  # warm-up
    t0 = time.perf_counter()
    for _ in range(repeats):
        fn()
    return (time.perf_counter() - t0) / repeats


def flops(fn) -> int:
    with FlopCounterMode(display=False) as counter:
        fn()
    return counter.get_total_flops()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenes", type=int, default=64)
    p.add_argument("--group", type=int, default=16)
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--dim", type=int, default=128)
    p.add_argument(
        "--conditioning",
        default=RECIPE_CONDITIONING,
        choices=CONDITIONINGS,
        help="flow-head conditioning (default: the one recipes/sft.py trains)",
    )
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--json", default="", help="also write the figures to this JSON file (dial_trl.benchmarking)")
    args = p.parse_args()
    torch.manual_seed(0)
    b, k = args.scenes, args.group
    policy = FlowPolicy(Normalizer.identity(), dim=args.dim, conditioning=args.conditioning)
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
    n = b * k

    def sample():
        with torch.no_grad():
            return actor(td.clone())

    def replay():
        lp = actor.get_dist(sampled).log_prob(sampled[keys.ACTION])
        lp.sum().backward()
        policy.zero_grad(set_to_none=True)

    # A plain matmul with the flow head's dominant shape, (tokens x dim) @ (dim x 4 dim), timed before and after
    # every workload: its rate moves by up to 2x between processes on a shared machine, so the ratios use the
    # median of all those readings.
    a, w = torch.randn(n * keys.FUTURE_STEPS, args.dim), torch.randn(args.dim, 4 * args.dim)
    mm_rates = []

    def reference() -> None:
        mm_rates.append(2 * a.shape[0] * a.shape[1] * w.shape[1] / timed(lambda: a @ w, max(args.repeats, 10)))

    kernels = KERNELS if args.conditioning != "additive" else ("exact",)
    figures = {}
    reference()
    for kernel in kernels:
        policy.set_kernels(kernel)
        sampled = sample()
        t_sample = timed(sample, args.repeats)
        reference()
        t_replay = timed(replay, args.repeats)
        reference()
        # the kernels run the same matmuls: their FLOPs are counted once, on the first (exact) kernels
        counted = figures["exact"][2:] if figures else (flops(sample), flops(replay))
        figures[kernel] = (t_sample, t_replay, *counted)
    mm_flops = sorted(mm_rates)[len(mm_rates) // 2]
    print(
        f"flow actor benchmark: B={b} scenes x K={k} rollouts, {args.steps} CPS steps, dim {args.dim}, "
        f"{sum(q.numel() for q in policy.parameters()) / 1e6:.2f} M params, {torch.get_num_threads()} threads"
    )
    for kernel, (t_sample, t_replay, f_sample, f_replay) in figures.items():
        print(
            f"  [{kernel}] sampling (with path log-prob): {t_sample * 1e3:8.1f} ms  {n / t_sample:9.0f} traj/s  "
            f"{f_sample / t_sample / 1e9:6.1f} GFLOP/s  ({f_sample / t_sample / mm_flops:.2f}x matmul)"
        )
        print(
            f"  [{kernel}] replay forward + backward    : {t_replay * 1e3:8.1f} ms  {n / t_replay:9.0f} traj/s  "
            f"{f_replay / t_replay / 1e9:6.1f} GFLOP/s  ({f_replay / t_replay / mm_flops:.2f}x matmul)"
        )
    print(
        f"  plain matmul {tuple(a.shape)} @ {tuple(w.shape)}: {mm_flops / 1e9:6.1f} GFLOP/s (reference: median of "
        f"{len(mm_rates)} readings, {min(mm_rates) / 1e9:.1f} to {max(mm_rates) / 1e9:.1f})"
    )
    if "fused" in figures:
        print(f"  replay time, fused / exact kernels: {figures['fused'][1] / figures['exact'][1]:.3f}x")
    if args.json:
        shape = f"{b} x K = {k}, {args.steps} CPS steps"
        t_sample, t_replay, f_sample, f_replay = figures["exact"]
        results = [
            result(f"sampling with path log-prob, {shape}", n / t_sample, "traj/s"),
            result("sampling FLOP/s / matmul FLOP/s", f_sample / t_sample / mm_flops, "x"),
            result(f"replay forward + backward, {shape}", n / t_replay, "traj/s"),
            result("replay FLOP/s / matmul FLOP/s", f_replay / t_replay / mm_flops, "x"),
        ]
        if "fused" in figures:
            ft_sample, ft_replay = figures["fused"][:2]
            results += [
                result("sampling, fused kernels", n / ft_sample, "traj/s"),
                result("replay forward + backward, fused kernels", n / ft_replay, "traj/s"),
                result("replay FLOP/s / matmul FLOP/s, fused kernels", f_replay / ft_replay / mm_flops, "x"),
                result("replay time, fused / exact kernels", ft_replay / t_replay, "x"),
            ]
        results.append(result("plain matmul of the head's shape", mm_flops / 1e9, "GFLOP/s"))
        details = {"matmul_gflops_readings": [r / 1e9 for r in mm_rates]}
        write_record(args.json, make_record("actor", results, vars(args), details))


if __name__ == "__main__":
    main()
