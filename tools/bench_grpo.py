"""Benchmark one GRPO iteration at the paper's defaults (4 scenes x K = 16, CPS 10 steps, 2 minibatches), split
by phase, for the TorchRL pipeline (SceneBanditEnv + MultiIntentCollector + MultiIntentGRPOLoss) and for the
same computation written as a minimal plain-PyTorch loop, in the same run. Prints the pipeline's overhead ratio.

    python tools/bench_grpo.py [--iterations 10] [--scenes 4] [--dim 128] [--kernels exact|fused]
    python tools/bench_grpo.py --windows 0 2 1   # the stochastic-step window: W = N (0), 2, 1, interleaved

Synthetic scenes (random observations and raters of the real shapes) are used, so no dataset is needed.
"""

from __future__ import annotations

from dial_trl.runtime.threads import set_wait_policy  # isort: skip

set_wait_policy()  # before torch loads: OpenMP reads its wait policy once (dial_trl/runtime/threads.py)

import copy
import dataclasses
import time

import torch

from dial_trl import flow_time, keys
from dial_trl.collectors.multi_intent import MultiIntentCollector
from dial_trl.envs.scene_bandit import SceneBanditEnv
from dial_trl.envs.synthetic import synthetic_scenes
from dial_trl.objectives.grpo import KL_COEF, MultiIntentGRPOLoss
from dial_trl.policy.actor import IntentFlowActor
from dial_trl.policy.model import CONDITIONINGS, KERNELS, RECIPE_CONDITIONING, FlowPolicy
from dial_trl.policy.normalizer import Normalizer
from dial_trl.policy.samplers import replay_step_log_prob, sample_chain
from dial_trl.reproduce.benchmarking import make_record, result, write_record
from dial_trl.rewards.rfs import rater_feedback_score, shaped_rfs
from dial_trl.runtime.config import option, parse_config


def torchrl_iteration(collector, loss_fn, optimizer, minibatches: int) -> dict[str, float]:
    t0 = time.perf_counter()
    batch = collector.next()
    t1 = time.perf_counter()
    for mb in torch.randperm(batch.batch_size[0]).chunk(minibatches):
        out = loss_fn(batch[mb])
        optimizer.zero_grad()
        (out["loss_objective"] + out["loss_kl_to_ref"]).backward()
        optimizer.step()
    t2 = time.perf_counter()
    return {
        "collect": t1 - t0,
        "policy": collector.timings["policy"],
        "reward": collector.timings["env_step"],
        "update": t2 - t1,
        "total": t2 - t0,
    }


def plain_iteration(
    policy, ref_policy, optimizer, scenes, order, g: int, k: int, steps: int, minibatches: int, gen: torch.Generator
) -> dict[str, float]:
    t0 = time.perf_counter()
    idx = order[:g]
    obs = {key: scenes[key][idx] for key in policy.observation_keys}
    intents = torch.arange(8).repeat_interleave(k // 8).expand(g, k).reshape(-1)
    group = torch.arange(g).repeat_interleave(k)
    times = flow_time.time_grid(steps)
    with torch.no_grad():
        prefix = policy.encode(obs)
        chain, step_lp = sample_chain(
            lambda x, t, c, q: policy.velocity(prefix[q], x, t, c),
            torch.randn(g * k, 20, 2, generator=gen),
            intents,
            group,
            times=times,
            sampler="cps",
            noise_level=0.5,
            generator=gen,
        )
    old = step_lp.sum(-1).reshape(g, k)
    t1 = time.perf_counter()
    pred = policy.normalizer.denormalize_action(chain[:, -1]).reshape(g, k, 20, 2)
    r, y, v = scenes[keys.RATER_TRAJECTORIES][idx], scenes[keys.RATER_SCORES][idx], scenes[keys.INIT_SPEED][idx, 0]
    reward = shaped_rfs(pred, r, y, v).score
    rater_feedback_score(pred, r, y, v)
    t2 = time.perf_counter()
    adv = (reward - reward.mean(-1, keepdim=True)) / (reward.std(-1, keepdim=True, unbiased=False) + 1e-6)
    chain_g, intents_g = chain.reshape(g, k, *chain.shape[1:]), intents.reshape(g, k)
    for mb in torch.randperm(g).chunk(minibatches):
        m = mb.numel()
        mobs = {key: val[mb] for key, val in obs.items()}
        grp = torch.arange(m).repeat_interleave(k)

        def logp(p, mobs=mobs, mb=mb, grp=grp, m=m):
            pre = p.encode(mobs)
            return (
                replay_step_log_prob(
                    lambda x, t, c, q: p.velocity(pre[q], x, t, c),
                    chain_g[mb].reshape(m * k, *chain.shape[1:]),
                    intents_g[mb].reshape(-1),
                    grp,
                    times=times,
                    sampler="cps",
                    noise_level=0.5,
                )
                .sum(-1)
                .reshape(m, k)
            )

        cur = logp(policy)
        with torch.no_grad():
            ref = logp(ref_policy)
        ratio = torch.exp(cur - old[mb])
        a = adv[mb]
        obj = -torch.minimum(ratio * a, ratio.clamp(0.8, 1.2) * a).mean()
        delta = ref - cur
        loss = obj + KL_COEF * (torch.exp(delta) - delta - 1).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    t3 = time.perf_counter()
    return {"collect": t2 - t0, "policy": t1 - t0, "reward": t2 - t1, "update": t3 - t2, "total": t3 - t0}


def window_benchmark(args: GRPOBenchConfig, base: FlowPolicy, scenes: dict) -> None:
    """Seconds per TorchRL GRPO iteration for each noise window of ``args.windows`` (0: every step), the settings
    interleaved iteration by iteration so that machine noise falls on all of them alike; ratios against the first."""
    setups = []
    for w in args.windows:
        policy = copy.deepcopy(base)
        actor = IntentFlowActor(
            policy, "cps", noise_level=0.5, num_steps=args.steps, share_prefix=True, noise_window=w or None
        )
        env = SceneBanditEnv(scenes, args.scenes, args.group)
        collector = MultiIntentCollector(env, actor, "multi", samples_per_intent=args.group // 8)
        optimizer = torch.optim.Adam(policy.parameters(), lr=1e-5)
        setups.append((w, collector, MultiIntentGRPOLoss(actor), optimizer, []))
    for i in range(args.iterations + 1):  # the first iteration of each is a warm-up
        for _, collector, loss_fn, optimizer, rows in setups:
            row = torchrl_iteration(collector, loss_fn, optimizer, 2)
            if i:
                rows.append(row)

    def mean(rows: list[dict[str, float]], key: str) -> float:
        return sum(r[key] for r in rows) / len(rows)

    print(
        f"GRPO iteration by noise window: {args.scenes} scenes x K={args.group}, CPS {args.steps} steps, dim "
        f"{args.dim}, 2 minibatches, {args.iterations} timed iterations each, {torch.get_num_threads()} threads"
    )
    print(f"  {'window W':10s} {'sample (s)':>11s} {'update (s)':>11s} {'total (s)':>10s} {'vs first':>9s}")
    first = mean(setups[0][4], "total")
    results = []
    for w, *_, rows in setups:
        label = f"W = {w}" if w else f"W = N ({args.steps - 1})"
        total = mean(rows, "total")
        sample, update = mean(rows, "policy"), mean(rows, "update")
        print(f"  {label:10s} {sample:11.3f} {update:11.3f} {total:10.3f} {total / first:9.2f}")
        results += [result(f"iteration, {label}", total, "s"), result(f"update phase, {label}", update, "s")]
    if args.json:
        write_record(args.json, make_record("grpo-window", results, vars(args), {str(s[0]): s[4] for s in setups}))


@dataclasses.dataclass
class GRPOBenchConfig:
    """The GRPO iteration tools/bench_grpo.py times."""

    iterations: int = option(10, "timed GRPO iterations per setting (after one warm-up)", ge=1)
    scenes: int = option(4, "scene groups G per iteration (DIAL §4.1: batch size 4)", ge=1)
    group: int = option(16, "samples K per scene (DIAL §4.1: 16)", ge=1)
    steps: int = option(flow_time.NUM_STEPS, "denoising steps N (DIAL §4.1)", ge=1)
    dim: int = option(128, "model width (the recipes' default, recipes/configuration_sft.py)", ge=1)
    conditioning: str = option(
        RECIPE_CONDITIONING, "flow-head conditioning (default: the one recipes/sft.py trains)", choices=CONDITIONINGS
    )
    kernels: str = option("exact", "flow-head kernels (FlowPolicy.set_kernels)", choices=KERNELS)
    json: str = option("", "also write the figures to this JSON file (dial_trl.reproduce.benchmarking)")
    windows: tuple[int, ...] | None = option(
        None, "time the iteration for each stochastic-step window W (0: every step) instead of TorchRL vs plain"
    )


def main(argv: list[str] | None = None) -> None:
    args = parse_config(GRPOBenchConfig, argv, description=__doc__)
    torch.manual_seed(0)
    scenes = synthetic_scenes(64)
    base = FlowPolicy(Normalizer.identity(), dim=args.dim, conditioning=args.conditioning).set_kernels(args.kernels)
    if args.windows:
        window_benchmark(args, base, scenes)
        return
    # TorchRL pipeline
    policy_a = copy.deepcopy(base)
    actor = IntentFlowActor(policy_a, "cps", noise_level=0.5, num_steps=args.steps, share_prefix=True)
    env = SceneBanditEnv(scenes, args.scenes, args.group)
    collector = MultiIntentCollector(env, actor, "multi", samples_per_intent=args.group // 8)
    loss_fn = MultiIntentGRPOLoss(actor)
    opt_a = torch.optim.Adam(policy_a.parameters(), lr=1e-5)
    # plain loop
    policy_b = copy.deepcopy(base)
    ref_policy = copy.deepcopy(base).requires_grad_(False)
    opt_b = torch.optim.Adam(policy_b.parameters(), lr=1e-5)
    gen = torch.Generator().manual_seed(0)
    rows_a, rows_b = [], []
    for i in range(args.iterations + 1):  # the first iteration of each is a warm-up
        ra = torchrl_iteration(collector, loss_fn, opt_a, 2)
        rb = plain_iteration(
            policy_b,
            ref_policy,
            opt_b,
            scenes,
            torch.randperm(64, generator=gen),
            args.scenes,
            args.group,
            args.steps,
            2,
            gen,
        )
        if i:
            rows_a.append(ra)
            rows_b.append(rb)

    def mean(rows, key):
        return sum(r[key] for r in rows) / len(rows)

    print(
        f"GRPO iteration benchmark: {args.scenes} scenes x K={args.group}, CPS {args.steps} steps, dim {args.dim}, "
        f"2 minibatches, {args.iterations} timed iterations, {torch.get_num_threads()} threads, {args.kernels} kernels"
    )
    print(f"  {'phase':10s} {'TorchRL (s)':>12s} {'plain (s)':>10s} {'ratio':>7s}")
    for key in ("policy", "reward", "update", "total"):
        a, b = mean(rows_a, key), mean(rows_b, key)
        print(f"  {key:10s} {a:12.3f} {b:10.3f} {a / b:7.2f}")
    print(f"  TorchRL pipeline overhead: {mean(rows_a, 'total') / mean(rows_b, 'total'):.3f}x the plain loop")
    if args.json:
        shape = f"{args.scenes} scenes x K = {args.group}"
        results = [result(f"TorchRL iteration, {shape}", mean(rows_a, "total"), "s")]
        results += [result(f"{key} phase (TorchRL)", mean(rows_a, key), "s") for key in ("policy", "reward", "update")]
        results += [
            result("plain-PyTorch iteration (same computation)", mean(rows_b, "total"), "s"),
            result("TorchRL / plain", mean(rows_a, "total") / mean(rows_b, "total"), "x"),
        ]
        details = {"torchrl": rows_a, "plain": rows_b}
        write_record(args.json, make_record("grpo", results, vars(args), details))


if __name__ == "__main__":
    main()
