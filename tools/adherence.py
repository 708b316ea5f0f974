"""Intent adherence, diversity and deployment RFS of checkpoints on their benchmark's held-out frames (adherence
is not in DIAL).

    python tools/adherence.py --checkpoints runs/sft/default/checkpoints/last.pt [more] --json out.json --figure c.png

For each checkpoint: adherence (non-logged / logged / all feasible intents realised, per CFG weight; per intent at
the deployment weight), D1 (mean pairwise ADE of the eight intent decodes, CFG off) and the deployment RFS
(classifier intent + CFG; NULL for ordinary SFT) on the held-out and full pool. Prints a Markdown table.
``--min_confidence 0.7 0.9`` adds the deployment RFS with the classifier abstaining (NULL, unguided) below each
top-intent probability, and the fraction of frames it abstained on. ``--cfg_slope 0.5 0.75`` adds the adherence
under the intent-adaptive CFG weight w + α·(max_j p_j − p_c) at the deployment weight, one column pair per α
(:mod:`dial_trl.policy.guidance`; the deployment RFS does not change with α). ``--route_from_intent`` adds the
adherence at the deployment weight when every request is decoded with the routing command its intent implies
(:func:`dial_trl.evaluation.adherence.route_from_intent_decoder`, a diagnostic: how much of a turn request a
contradicting routing command overrides), with its per-intent fractions in the JSON.
"""

from __future__ import annotations

from dial_trl.runtime.cli import interrupt_quietly  # isort: skip

interrupt_quietly("adherence")  # Ctrl-C while torch loads: one line, status 130 (dial_trl/runtime/cli.py)

from dial_trl.runtime.threads import set_wait_policy  # isort: skip

set_wait_policy()  # before torch loads: OpenMP reads its wait policy once (dial_trl/runtime/threads.py)

import dataclasses
import functools
import json
from pathlib import Path

from dial_trl.flow_time import NUM_STEPS  # noqa: E402  (loads torch: after the wait policy)
from dial_trl.policy.guidance import DEPLOYMENT_WEIGHT  # noqa: E402  (loads torch: after the wait policy)
from dial_trl.runtime.config import option, parse_config  # noqa: E402


def summary(result, *extra: str) -> dict:
    """An :class:`~dial_trl.evaluation.adherence.Adherence` for the JSON: its fractions and counts, plus the
    ``extra`` fields named (``per_intent``, ``confusion`` as nested lists)."""
    out = {"overall": result.overall, "logged": result.logged, "non_logged": result.non_logged}
    for field in extra:
        value = getattr(result, field)
        out[field] = value.tolist() if field == "confusion" else value
    out["counts"] = result.counts
    return out


@dataclasses.dataclass
class AdherenceConfig:
    """What tools/adherence.py measures, of which checkpoints."""

    checkpoints: tuple[Path, ...] = option(
        (), "SFT or GRPO checkpoints (runs/<recipe>/<name>/checkpoints/last.pt)", required=True
    )
    cfg_weight: float = option(DEPLOYMENT_WEIGHT, "deployment CFG weight (dial_trl.policy.guidance.DEPLOYMENT_WEIGHT)")
    num_steps: int = option(NUM_STEPS, "ODE steps of every decode (DIAL §4.1)", ge=1)
    min_confidence: tuple[float, ...] = option(
        (), "also the deployment RFS when the classifier abstains below each of these top-intent probabilities"
    )
    cfg_slope: tuple[float, ...] = option(
        (), "also the adherence under the intent-adaptive CFG weight with each of these slopes (alpha)"
    )
    route_from_intent: bool = option(
        False, "also the adherence with each request decoded under the routing command its intent implies"
    )
    threads: int = option(2, "torch threads (1 when another process shares the cores)", ge=1)
    json: Path | None = option(None, "write every number here")
    figure: Path | None = option(None, "confusion matrices at the deployment weight")


def measure(ckpt: Path, args: AdherenceConfig, weights: list[float]) -> tuple[dict, list[str], object]:
    """One checkpoint's numbers: (its JSON entry, its table row, its adherence at the deployment weight or None)."""
    from dial_trl.evaluation.adherence import intent_adherence, route_from_intent_decoder
    from dial_trl.evaluation.diversity import diversity_metrics
    from dial_trl.evaluation.rfs_eval import evaluate_on_pool
    from dial_trl.runtime.datasets import checkpoint_benchmark
    from dial_trl.runtime.policy_io import policy_from_checkpoint
    from dial_trl.splits import pool_held_out

    policy, payload = policy_from_checkpoint(ckpt)
    bench = checkpoint_benchmark(payload, tuple(policy.image_keys))
    pool, held = bench.pool.frames, pool_held_out(bench)
    unconditional = bool(payload.get("unconditional"))

    deployment_rfs = functools.partial(
        evaluate_on_pool,
        policy,
        pool,
        held,
        cfg_weight=args.cfg_weight,
        num_steps=args.num_steps,
        unconditional=unconditional,
        best_of=False,
    )
    rfs = deployment_rfs()
    div = diversity_metrics(policy, pool[held], args.num_steps, unconditional=unconditional)
    adh = {} if unconditional else intent_adherence(policy, pool[held], cfg_weights=weights, num_steps=args.num_steps)
    abstain = {tau: deployment_rfs(min_confidence=tau) for tau in ([] if unconditional else args.min_confidence)}
    adaptive = {
        a: intent_adherence(policy, pool[held], cfg_weights=(args.cfg_weight,), num_steps=args.num_steps, cfg_slope=a)[
            args.cfg_weight
        ]
        for a in ([] if unconditional else args.cfg_slope)
    }
    routed = (
        intent_adherence(
            None,
            pool[held],
            cfg_weights=(args.cfg_weight,),
            decode=route_from_intent_decoder(policy, num_steps=args.num_steps),
            all_intents=False,
        )[args.cfg_weight]
        if args.route_from_intent and not unconditional
        else None
    )
    entry = {
        "rfs": rfs,
        "abstain": {str(tau): m for tau, m in abstain.items()},
        "diversity": div,
        "adherence": {str(w): summary(a, "per_intent", "confusion") for w, a in adh.items()},
        "adaptive": {str(alpha): summary(a) for alpha, a in adaptive.items()},
        "route_from_intent": None if routed is None else summary(routed, "per_intent"),
    }
    dep = adh.get(args.cfg_weight)
    row = [
        str(ckpt),
        *[f"{100 * adh[w].non_logged:.1f}" if adh else "--" for w in weights],
        f"{100 * dep.logged:.1f}" if dep else "--",
        f"{div['D1']:.2f}",
        f"{rfs['rfs/held_out']:.3f}",
        f"{rfs['rfs/full']:.3f}",
        f"{rfs['intent/accuracy']:.3f}",
        *[
            f"{abstain[t]['rfs/held_out']:.3f} / {abstain[t]['rfs/full']:.3f} "
            f"({100 * abstain[t]['intent/abstained']:.0f}%)"
            if t in abstain
            else "--"
            for t in args.min_confidence
        ],
        *[
            f"{100 * adaptive[a].non_logged:.1f} / {100 * adaptive[a].logged:.1f}" if a in adaptive else "--"
            for a in args.cfg_slope
        ],
        *(
            [f"{100 * routed.non_logged:.1f} / {100 * routed.logged:.1f}" if routed else "--"]
            if args.route_from_intent
            else []
        ),
    ]
    return entry, row, dep


def header(args: AdherenceConfig, weights: list[float]) -> list[str]:
    return [
        "checkpoint",
        *[f"non-logged w={w:g} %" for w in weights],
        f"logged w={args.cfg_weight:g} %",
        "D1 (m)",
        "held RFS",
        "full RFS",
        "intent acc.",
        *[f"held / full RFS, abstain below p={t:g} (abstained)" for t in args.min_confidence],
        *[f"non-logged / logged %, adaptive a={a:g}" for a in args.cfg_slope],
        *(["non-logged / logged %, route from intent"] if args.route_from_intent else []),
    ]


def main(argv: list[str] | None = None) -> None:
    args = parse_config(AdherenceConfig, argv, description=__doc__)
    from dial_trl.evaluation.adherence import ADHERENCE_WEIGHTS, plot_confusion
    from dial_trl.reproduce.plots import markdown_table
    from dial_trl.runtime.threads import configure_threads

    configure_threads(args.threads)
    weights = sorted({*ADHERENCE_WEIGHTS, args.cfg_weight})
    results, rows, confusion = {}, [], {}
    for ckpt in args.checkpoints:
        results[str(ckpt)], row, dep = measure(ckpt, args, weights)
        rows.append(row)
        if dep is not None:
            confusion[ckpt.parent.parent.name] = dep
    print(markdown_table(header(args, weights), rows))
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    if args.figure and confusion:
        plot_confusion(confusion, str(args.figure))


if __name__ == "__main__":
    from dial_trl.runtime.cli import run_cli

    run_cli(main, "adherence")
