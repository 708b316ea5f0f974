"""DIAL's premise on a benchmark, measured before any RL (DIAL §1, §4.2, Figures 1 and 3; dial_trl.evaluation.premise).

    python tools/premise.py --intent runs/sft/lt-s0/checkpoints/last.pt runs/sft/lt-s1/checkpoints/last.pt \
        --ordinary runs/sft/lt-uncond-s0/checkpoints/last.pt runs/sft/lt-uncond-s1/checkpoints/last.pt \
        --json premise.json --markdown premise.md

Intent and ordinary SFT checkpoints are paired by position (seed i with seed i). On the held-out pool frames of
their benchmark:

- P1: share of frames where raters score another maneuver ≥ 2 m away ≥ 2 points above the logged one (data only);
- P2: the logged trajectory's mean standard RFS (WOD-E2E: 8.13);
- P3: ordinary SFT's expected best-of-K minus the logged trajectory, K = 1 … N, mean ± 2 SE over scenes;
- P4: pooled-intent best-of-K (K/8 per intent) minus ordinary SFT's, K = 8 … N;
- P5: median over scenes of the RFS std within a group of 16: ordinary samples vs the multi-intent group (8 × 2);
- P6: share of scenes where the best sample of a feasible non-logged intent in the multi-intent group beats the
  best of 16 ordinary samples.

Proposals are the report's cached ODE decodes (``proposals-unconditional``, ``proposals-pooled``; the same cache as
``recipes/report.py`` under ``--cache``), so a report that ran first makes this take seconds.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--intent", nargs="+", required=True, type=Path, help="intent SFT checkpoints, one per seed")
    p.add_argument("--ordinary", nargs="+", required=True, type=Path, help="ordinary SFT checkpoints, same seeds")
    p.add_argument("--n", type=int, default=128, help="proposals per scene and strategy (a multiple of 8)")
    p.add_argument("--num-steps", type=int, default=10, help="ODE steps of every decode")
    p.add_argument("--cache", type=Path, default=Path("runs/eval-cache"), help="the report's evaluation cache")
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--markdown", type=Path, default=None)
    args = p.parse_args()
    if len(args.intent) != len(args.ordinary):
        raise SystemExit("give one ordinary SFT checkpoint per intent checkpoint (paired seeds)")
    if args.n % 8 or args.n < 16:
        raise SystemExit("--n must be a multiple of 8 and at least 16")

    import torch

    from dial_trl import keys
    from dial_trl.data import load_benchmark
    from dial_trl.evaluation.best_of_k import expected_best_of_k, expected_best_pooled, paired_margin
    from dial_trl.evaluation.premise import (
        another_maneuver_preferred,
        multi_intent_group,
        other_maneuver_beats_ordinary,
        within_group_spread,
    )
    from dial_trl.intents import NUM_INTENTS, rater_intents
    from dial_trl.reproduce.cache import EvalCache
    from dial_trl.reproduce.ceiling import k_values
    from dial_trl.reproduce.tasks import EvalTask
    from dial_trl.rewards.rfs import rater_feedback_score
    from dial_trl.runtime.datasets import sft_dataset
    from dial_trl.runtime.policy_io import policy_from_checkpoint
    from dial_trl.splits import pool_held_out

    policy, payload = policy_from_checkpoint(args.intent[0])
    bench = load_benchmark(sft_dataset(payload)[0], tuple(policy.image_keys))
    pool, held = bench.pool.frames, pool_held_out(bench)
    h = pool[held]
    v0 = h[keys.INIT_SPEED].reshape(-1)
    logged = rater_feedback_score(h[keys.ACTION], h[keys.RATER_TRAJECTORIES], h[keys.RATER_SCORES], v0).score.double()
    logged_intent = h[keys.INTENT].reshape(-1)
    p1 = another_maneuver_preferred(
        h[keys.RATER_TRAJECTORIES], h[keys.RATER_SCORES], h[keys.ACTION], logged, logged_intent, init_speed=v0
    )
    feasible = torch.zeros(len(logged), NUM_INTENTS, dtype=torch.bool)
    ri = rater_intents(h[keys.RATER_TRAJECTORIES], v0)
    real = h[keys.RATER_SCORES] >= 0
    for i in range(len(logged)):
        feasible[i, ri[i][real[i]].long()] = True
        feasible[i, int(logged_intent[i])] = True
    settings = {
        "benchmark": [bench.meta.get("benchmark_version"), bench.meta.get("content_hash")],
        "scenes": int(held.sum()),
        "num_steps": args.num_steps,
        "n": args.n,
    }
    cache = EvalCache(args.cache)
    ks = k_values(args.n)
    seeds = []
    for intent_ckpt, ordinary_ckpt in zip(args.intent, args.ordinary, strict=True):
        intent_model, _ = policy_from_checkpoint(intent_ckpt)
        ordinary_model, _ = policy_from_checkpoint(ordinary_ckpt)
        ordinary = EvalTask("proposals-unconditional", ordinary_ckpt, settings).get(cache, ordinary_model, h).double()
        pooled = EvalTask("proposals-pooled", intent_ckpt, settings).get(cache, intent_model, h).double()
        pooled = pooled.reshape(-1, NUM_INTENTS, args.n // NUM_INTENTS)
        p3 = {k: paired_margin(expected_best_of_k(ordinary, k), logged) for k in ks}
        p4 = {
            k: paired_margin(expected_best_pooled(pooled, k // NUM_INTENTS), expected_best_of_k(ordinary, k))
            for k in ks
            if k % NUM_INTENTS == 0
        }
        seeds.append(
            {
                "intent": str(intent_ckpt),
                "ordinary": str(ordinary_ckpt),
                "P3": {k: {"mean": m, "stderr": e} for k, (m, e) in p3.items()},
                "P4": {k: {"mean": m, "stderr": e} for k, (m, e) in p4.items()},
                "P5_ordinary": float(within_group_spread(ordinary[:, :16]).median()),
                "P5_multi": float(within_group_spread(multi_intent_group(pooled, 2)).median()),
                "P6": float(
                    other_maneuver_beats_ordinary(pooled, ordinary, feasible, logged_intent, 2).double().mean()
                ),
            }
        )
    result = {
        "benchmark": settings["benchmark"],
        "held_out_scenes": settings["scenes"],
        "P1": float(p1.double().mean()),
        "P2": float(logged.mean()),
        "seeds": seeds,
    }
    text = markdown(result, ks)
    print(text)
    if args.json:
        args.json.write_text(json.dumps(result, indent=1))
    if args.markdown:
        args.markdown.write_text(text)


def markdown(r: dict, ks: list[int]) -> str:
    def mean_std(xs: list[float]) -> str:
        import statistics

        return f"{statistics.mean(xs):.3f}" + (f" ± {statistics.stdev(xs):.3f}" if len(xs) > 1 else " (one seed)")

    seeds = r["seeds"]
    lines = [
        f"Premise on {r['held_out_scenes']} held-out scenes (benchmark {r['benchmark']}), {len(seeds)} SFT seed(s); "
        "per-seed margins are mean ± 2 SE over scenes.",
        "",
        f"- P1, raters prefer another maneuver: {100 * r['P1']:.1f}% of scenes",
        f"- P2, logged trajectory's RFS: {r['P2']:.3f}",
        f"- P5, within-group RFS std (median over scenes): ordinary {mean_std([s['P5_ordinary'] for s in seeds])}, "
        f"multi-intent {mean_std([s['P5_multi'] for s in seeds])}",
        f"- P6, a non-logged feasible intent's best sample beats the best of 16 ordinary: "
        f"{mean_std([100 * s['P6'] for s in seeds])} %",
        "",
        "| K | P3: ordinary best-of-K − logged | P4: pooled intents − ordinary |",
        "|---|---|---|",
    ]
    for k in ks:
        p3 = "; ".join(f"{s['P3'][k]['mean']:+.3f} ± {2 * s['P3'][k]['stderr']:.3f}" for s in seeds)
        p4 = "; ".join(f"{s['P4'][k]['mean']:+.3f} ± {2 * s['P4'][k]['stderr']:.3f}" for s in seeds if k in s["P4"])
        lines.append(f"| {k} | {p3} | {p4 or '–'} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
