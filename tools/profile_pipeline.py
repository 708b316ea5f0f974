"""Where the time goes: SFT steps, GRPO iterations and the evaluations, phase by phase, on the real pipeline.

    python tools/profile_pipeline.py [--sft_checkpoint runs/sft/default/checkpoints/last.pt] [--json FILE]

Builds what the recipes build from the checkpoint and its benchmark (the default model, the recipes' default
settings) and times each phase over ``--repeats`` runs after a warm-up, then profiles one more run of each part
with ``torch.profiler`` and lists the operators with the most self CPU time:

- **SFT step** (batch 64): batch gathering from the in-memory training frames, loss forward, backward, AdamW step;
- **GRPO iteration** (4 scenes x K = 16, CPS 10 steps, 2 minibatches): collect (policy sampling with path
  log-probs; env step = reward), then per minibatch the replay under the current weights, the reference replay,
  backward, Adam step;
- **evaluations**: what a training evaluation decodes — the deployment decode of the whole pool (classifier
  intent + CFG) and adherence decodes of the held-out frames' feasible intents at each CFG weight (GRPO: the
  deployment weight; SFT: all four) — and what the report decodes per model: adherence over all eight intents,
  and best-of-K sampling.

Prints Markdown tables (reports/perf.md keeps them); ``--json`` writes every figure as a benchmark record.
Wall times depend on what else runs: profile on an idle machine.
"""

from __future__ import annotations

from dial_trl.runtime.threads import set_wait_policy  # isort: skip

set_wait_policy()

import dataclasses
import time
from collections.abc import Callable
from pathlib import Path

import torch
from torch.profiler import ProfilerActivity, profile

from dial_trl import keys
from dial_trl.collectors.multi_intent import MultiIntentCollector
from dial_trl.envs.scene_bandit import SceneBanditEnv
from dial_trl.evaluation.adherence import intent_adherence
from dial_trl.evaluation.rfs_eval import evaluate_on_pool
from dial_trl.flow_time import NUM_STEPS
from dial_trl.objectives.flow_matching import FlowMatchingLoss
from dial_trl.objectives.grpo import MultiIntentGRPOLoss
from dial_trl.policy.actor import IntentFlowActor
from dial_trl.policy.deployment import ode_decode
from dial_trl.policy.guidance import DEPLOYMENT_WEIGHT
from dial_trl.reproduce.benchmarking import make_record, result, write_record
from dial_trl.rewards.rfs import make_reward_fn
from dial_trl.runtime.config import option, parse_config
from dial_trl.runtime.datasets import checkpoint_benchmark
from dial_trl.runtime.policy_io import policy_from_checkpoint
from dial_trl.runtime.threads import configure_threads
from dial_trl.splits import pool_held_out


class Phases:
    """Accumulates wall seconds per named phase."""

    def __init__(self) -> None:
        self.total: dict[str, float] = {}

    def add(self, name: str, seconds: float) -> None:
        self.total[name] = self.total.get(name, 0.0) + seconds

    def time(self, name: str, fn: Callable[[], object]) -> object:
        t0 = time.perf_counter()
        out = fn()
        self.add(name, time.perf_counter() - t0)
        return out


def top_ops(fn: Callable[[], object], n: int) -> list[tuple[str, float, int]]:
    """(operator, self CPU ms, calls) of the ``n`` operators with most self CPU time in one call of ``fn``."""
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        fn()
    events = sorted(prof.key_averages(), key=lambda e: e.self_cpu_time_total, reverse=True)
    return [(e.key, e.self_cpu_time_total / 1e3, e.count) for e in events[:n]]


def print_phases(title: str, phases: Phases, repeats: int, unit: str) -> list[dict]:
    total = sum(phases.total.values())
    print(f"\n### {title} ({repeats} timed {unit}s)\n\n| phase | ms per {unit} | share |\n|---|---|---|")
    rows = []
    for name, sec in phases.total.items():
        print(f"| {name} | {1e3 * sec / repeats:.1f} | {100 * sec / total:.0f}% |")
        rows.append(result(f"{title}: {name}", 1e3 * sec / repeats, f"ms/{unit}"))
    print(f"| **total** | **{1e3 * total / repeats:.1f}** | |")
    return [*rows, result(f"{title}: total", 1e3 * total / repeats, f"ms/{unit}")]


def print_ops(title: str, ops: list[tuple[str, float, int]]) -> None:
    print(f"\nTop operators by self CPU time, {title}:\n\n| operator | self ms | calls |\n|---|---|---|")
    for name, ms, calls in ops:
        print(f"| `{name}` | {ms:.1f} | {calls} |")


def profile_sft(policy, train, repeats: int, top: int) -> list[dict]:
    loss_fn = FlowMatchingLoss(policy)
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-6)
    g = torch.Generator().manual_seed(0)
    phases = Phases()

    def step(ph: Phases) -> None:
        idx = torch.randint(0, train.batch_size[0], (64,), generator=g)
        batch = ph.time("gather batch", lambda: train[idx])
        out = ph.time("loss forward", lambda: loss_fn(batch))
        loss = out["loss_flow"] + out["loss_intent"]
        opt.zero_grad(set_to_none=True)
        ph.time("backward", loss.backward)
        ph.time("optimizer step", opt.step)

    for _ in range(3):
        step(Phases())
    for _ in range(repeats):
        step(phases)
    rows = print_phases("SFT step", phases, repeats, "step")
    print_ops("one SFT step", top_ops(lambda: step(Phases()), top))
    return rows


def profile_grpo(policy, pool, held, repeats: int, top: int) -> list[dict]:
    env = SceneBanditEnv(pool[~held], 4, 16, make_reward_fn("main", True), image_keys=tuple(policy.image_keys))
    actor = IntentFlowActor(policy, "cps", noise_level=0.5, num_steps=NUM_STEPS, share_prefix=True)
    loss_fn = MultiIntentGRPOLoss(actor)
    collector = MultiIntentCollector(
        env, actor, "multi", samples_per_intent=2, intent_predictor=actor.predict_intent, seed=0
    )
    opt = torch.optim.Adam(policy.parameters(), lr=1e-9)  # tiny: the weights stay where SFT left them
    phases = Phases()

    def iteration(ph: Phases) -> None:
        t0 = time.perf_counter()
        batch = collector.next()
        policy_s, env_s = collector.timings["policy"], collector.timings["env_step"]
        ph.add("collect: policy sampling", policy_s)
        ph.add("collect: env step (reward)", env_s)
        ph.add("collect: collector bookkeeping", time.perf_counter() - t0 - policy_s - env_s)
        for mb in torch.randperm(4).chunk(2):
            sub = batch[mb]
            # the loss forward holds both replays: the reference one is timed alone and subtracted below
            ph.time("update: reference replay (no grad)", lambda s=sub: loss_fn.reference_log_prob(s))
            out = ph.time("update: current replay + loss", lambda s=sub: loss_fn(s))
            opt.zero_grad(set_to_none=True)
            ph.time("update: backward", (out["loss_objective"] + out["loss_kl_to_ref"]).backward)
            ph.time("update: optimizer step", opt.step)

    iteration(Phases())
    for _ in range(repeats):
        iteration(phases)
    phases.total["update: current replay + loss"] -= phases.total["update: reference replay (no grad)"]
    rows = print_phases("GRPO iteration", phases, repeats, "iteration")
    print_ops("one GRPO iteration", top_ops(lambda: iteration(Phases()), top))
    return rows


def profile_eval(policy, pool, held, weights: tuple[float, ...], best_of_k: int) -> list[dict]:
    phases = Phases()
    phases.time(
        f"deployment decode, whole pool (CFG w = {DEPLOYMENT_WEIGHT:g})",
        lambda: evaluate_on_pool(policy, pool, held, best_of=False),
    )
    for w in weights:  # what a training evaluation decodes (feasible intents) and what the report decodes (all 8)
        phases.time(
            f"adherence, feasible intents, w = {w:g}",
            lambda w=w: intent_adherence(policy, pool[held], cfg_weights=(w,), all_intents=False),
        )
    phases.time(
        f"adherence, all 8 intents, w = {DEPLOYMENT_WEIGHT:g} (report)",
        lambda: intent_adherence(policy, pool[held], cfg_weights=(DEPLOYMENT_WEIGHT,)),
    )
    held_pool = pool[held]
    noise = torch.randn(
        held_pool.batch_size[0], best_of_k, keys.FUTURE_STEPS, 2, generator=torch.Generator().manual_seed(0)
    )
    intents = torch.arange(8).repeat(best_of_k // 8 + 1)[:best_of_k].expand(held_pool.batch_size[0], -1)
    phases.time(
        f"best-of-K sampling, held-out, N = {best_of_k} (CFG w = {DEPLOYMENT_WEIGHT:g})",
        lambda: ode_decode(policy, held_pool, intents, cfg_weight=DEPLOYMENT_WEIGHT, noise=noise),
    )
    return print_phases("evaluations", phases, 1, "evaluation")


@dataclasses.dataclass
class ProfileConfig:
    """What tools/profile_pipeline.py profiles."""

    sft_checkpoint: str = option("runs/sft/default/checkpoints/last.pt", "the SFT checkpoint profiled")
    parts: tuple[str, ...] = option(
        ("sft", "grpo", "eval"), "pipeline stages profiled", choices=("sft", "grpo", "eval")
    )
    repeats: int = option(10, "timed SFT steps / GRPO iterations", ge=1)
    top: int = option(12, "operators listed per profile", ge=1)
    best_of_k: int = option(64, "K of the profiled best-of-K evaluation", ge=1)
    threads: int = option(2, "torch threads", ge=1)
    json: str = option("", "also write the profile to this JSON file")


def main(argv: list[str] | None = None) -> None:
    args = parse_config(ProfileConfig, argv, description=__doc__)
    if not Path(args.sft_checkpoint).exists():
        raise SystemExit(f"no SFT checkpoint at {args.sft_checkpoint}: run recipes/sft.py first")
    configure_threads(args.threads)
    torch.manual_seed(0)
    policy, payload = policy_from_checkpoint(args.sft_checkpoint)
    bench = checkpoint_benchmark(payload, tuple(policy.image_keys))
    pool, held = bench.pool.frames, pool_held_out(bench)
    print(
        f"profile of {args.sft_checkpoint}: {sum(q.numel() for q in policy.parameters()) / 1e6:.2f} M parameters, "
        f"{torch.get_num_threads()} threads"
    )
    rows = []
    if "sft" in args.parts:
        rows += profile_sft(policy, bench.train.frames, args.repeats, args.top)
    if "grpo" in args.parts:
        rows += profile_grpo(policy, pool, held, args.repeats, args.top)
    if "eval" in args.parts:
        rows += profile_eval(policy, pool, held, (1.0, 1.5, 2.0, 3.0), args.best_of_k)
    if args.json:
        write_record(args.json, make_record("profile", rows, {k: v for k, v in vars(args).items()}))


if __name__ == "__main__":
    main()
