"""DIAL's premise on a benchmark, measured before any RL (DIAL §1, §4.2, Figures 1 and 3): the report's ``Premise``
section and ``tools/premise.py``.

On the held-out pool frames of the SFT models' benchmark, with intent and ordinary SFT checkpoints paired by seed:

- P1: share of frames where raters score another maneuver ≥ 2 m away ≥ 2 points above every rater of the logged
  maneuver (data only; :func:`dial_trl.evaluation.premise.another_maneuver_preferred`);
- P2: the logged trajectory's mean standard RFS (WOD-E2E: 8.13);
- P3: ordinary SFT's expected best-of-K minus the logged trajectory, K = 1 … N, mean ± SE over scenes;
- P4: pooled-intent best-of-K (K/8 per intent) minus ordinary SFT's, K = 8 … N;
- P5: median over scenes of the RFS std within a group of 16: ordinary samples vs the multi-intent group (8 × 2);
- P6: share of scenes where the best sample of a feasible non-logged intent in the multi-intent group beats the
  best of 16 ordinary samples.

Proposals are the report's cached ODE decodes (``proposals-unconditional``, ``proposals-pooled``; the same cache
entries as the best-of-K ceiling), so after a report this takes seconds. Not in DIAL as a measurement: the paper
states the premise on WOD-E2E; these numbers test whether a benchmark has it.
"""

from __future__ import annotations

import statistics
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from dial_trl import keys
from dial_trl.evaluation.best_of_k import expected_best_of_k, expected_best_pooled, paired_margin
from dial_trl.evaluation.premise import (
    another_maneuver_preferred,
    multi_intent_group,
    other_maneuver_beats_ordinary,
    within_group_spread,
)
from dial_trl.flow_time import NUM_STEPS
from dial_trl.intents import NUM_INTENTS, rater_intents
from dial_trl.reproduce.cache import EvalCache
from dial_trl.reproduce.ceiling import k_values
from dial_trl.reproduce.tasks import EvalTask, warm_cache
from dial_trl.rewards.rfs import rater_feedback_score
from dial_trl.runtime.datasets import benchmark_key, checkpoint_benchmark
from dial_trl.runtime.policy_io import policy_from_checkpoint
from dial_trl.splits import pool_split_masks

#: The design targets of a benchmark built to have DIAL's premise (the long-tail preset's specification).
TARGETS = {
    "P1": "≥ 40%",
    "P2": "7.5–8.5 (WOD-E2E 8.13)",
    "P3": "at the largest K (DIAL: 128) not above 0 beyond 2 SE",
    "P4": "at the largest K (DIAL: 128) above 0 beyond 2 SE",
    "P5": "reported",
    "P6": "≥ 30%",
}


def premise_tasks(
    intent_ckpts: Sequence[Path], ordinary_ckpts: Sequence[Path], settings: dict[str, Any]
) -> list[tuple[EvalTask, EvalTask]]:
    """(ordinary proposals, pooled-intent proposals) per seed pair; ``settings`` as the ceiling's (with ``n``)."""
    if len(intent_ckpts) != len(ordinary_ckpts):
        raise ValueError("give one ordinary SFT checkpoint per intent checkpoint (paired seeds)")
    return [
        (EvalTask("proposals-unconditional", o, settings), EvalTask("proposals-pooled", i, settings))
        for i, o in zip(intent_ckpts, ordinary_ckpts, strict=True)
    ]


def check_roles(intent_ckpts: Sequence[Path], ordinary_ckpts: Sequence[Path]) -> None:
    """Each intent checkpoint is an SFT model trained with intents, each ordinary one an SFT model trained without,
    and all of them on the same data (one content hash); else a :class:`ValueError` naming the checkpoint (a GRPO
    checkpoint as ordinary, the two roles swapped, or an ordinary model of another benchmark gave full tables)."""
    from dial_trl.runtime.checkpoint import load_checkpoint

    hashes = {}
    for role, paths, want in (("--intent", intent_ckpts, False), ("--ordinary", ordinary_ckpts, True)):
        for path in paths:
            payload = load_checkpoint(path)
            if payload.get("kind") != "sft":
                raise ValueError(f"{role} {path}: a {payload.get('kind', 'unknown')!r} checkpoint, not an SFT one")
            if bool(payload.get("unconditional")) != want:
                what = "without intents (ordinary SFT)" if payload.get("unconditional") else "with intents"
                raise ValueError(f"{role} {path}: trained {what}; the roles are swapped or the checkpoint is wrong")
            hashes[str(path)] = payload.get("dataset_hash")
    if len(set(hashes.values())) > 1:
        listed = ", ".join(f"{p} ({h})" for p, h in hashes.items())
        raise ValueError(f"the checkpoints were trained on different data: {listed}")


def measure_premise(
    intent_ckpts: Sequence[Path],
    ordinary_ckpts: Sequence[Path],
    cache: EvalCache,
    *,
    n: int = 128,
    num_steps: int = NUM_STEPS,
    jobs: int = 1,
    split: str = "held_out",
    launcher: Any = None,
) -> dict[str, Any]:
    """P1–P6 (module doc) for SFT checkpoints paired by position → a JSON-able dict: ``P1``, ``P2`` and per seed
    ``P3``/``P4`` ({K: {mean, stderr}}), ``P5_ordinary``, ``P5_multi``, ``P6``. ``n``: proposals per scene and
    strategy, a multiple of 8 and at least 16; ``jobs`` > 1 computes the proposals the cache lacks in that many worker
    processes first (:func:`~dial_trl.reproduce.tasks.warm_cache`; with a submitit ``launcher``, as cluster jobs).
    ``split``: the pool split measured on,
    ``held_out`` (DIAL §4.1's 100) or, on builds that have one, ``test`` (:func:`dial_trl.splits.pool_split_masks`).
    """
    if n % NUM_INTENTS or n < 16:
        raise ValueError(f"n must be a multiple of {NUM_INTENTS} and at least 16, got {n}")
    if len(intent_ckpts) != len(ordinary_ckpts) or not intent_ckpts:
        raise ValueError("give one ordinary SFT checkpoint per intent checkpoint (paired seeds), at least one pair")
    check_roles(intent_ckpts, ordinary_ckpts)
    policy, payload = policy_from_checkpoint(intent_ckpts[0])
    bench = checkpoint_benchmark(payload, tuple(policy.image_keys))
    masks = pool_split_masks(bench)
    if split not in ("held_out", "test"):
        raise ValueError(f"split must be 'held_out' or 'test', got {split!r}")
    held = masks[split]
    if not bool(held.any()):
        raise ValueError(f"the benchmark at {bench.root} has no {split} split (build a preset with a test split)")
    h = bench.pool.frames[held]
    v0 = h[keys.INIT_SPEED].reshape(-1)
    logged = rater_feedback_score(h[keys.ACTION], h[keys.RATER_TRAJECTORIES], h[keys.RATER_SCORES], v0).score.double()
    logged_intent = h[keys.INTENT].reshape(-1)
    p1 = another_maneuver_preferred(
        h[keys.RATER_TRAJECTORIES], h[keys.RATER_SCORES], h[keys.ACTION], logged, logged_intent, init_speed=v0
    )
    # feasible intents per scene: those of its real raters, plus the logged one
    real = h[keys.RATER_SCORES] >= 0
    ri = rater_intents(h[keys.RATER_TRAJECTORIES], v0).long()
    feasible = torch.zeros(len(logged), NUM_INTENTS, dtype=torch.bool)
    feasible.scatter_(1, torch.where(real, ri, logged_intent[:, None].long()), True)
    feasible[torch.arange(len(logged)), logged_intent.long()] = True
    settings = {
        "benchmark": benchmark_key(bench),  # the data files as they are now: an edit is a new entry
        "scenes": int(held.sum()),
        "num_steps": num_steps,
        "n": n,
        **({"split": split} if split != "held_out" else {}),  # held-out entries keep their cache keys
    }
    ks = k_values(n)
    tasks = premise_tasks(intent_ckpts, ordinary_ckpts, settings)
    warm_cache([t for pair in tasks for t in pair], cache, h, jobs=jobs, launcher=launcher)
    seeds = [
        {
            "intent": str(pooled_task.ckpt),
            "ordinary": str(ordinary_task.ckpt),
            **seed_premise(
                ordinary_task.get(cache, None, h).double(),
                pooled_task.get(cache, None, h).double().reshape(-1, NUM_INTENTS, n // NUM_INTENTS),
                logged=logged,
                feasible=feasible,
                logged_intent=logged_intent,
                ks=ks,
            ),
        }
        for ordinary_task, pooled_task in tasks
    ]
    return {
        "benchmark": settings["benchmark"],
        "held_out_scenes": settings["scenes"],
        "split": split,
        "n": n,
        "P1": float(p1.double().mean()),
        "P2": float(logged.mean()),
        "seeds": seeds,
    }


def seed_premise(
    ordinary: torch.Tensor,
    pooled: torch.Tensor,
    *,
    logged: torch.Tensor,
    feasible: torch.Tensor,
    logged_intent: torch.Tensor,
    ks: Sequence[int],
) -> dict[str, Any]:
    """P3–P6 of one SFT seed pair from its proposals' scores: ``ordinary`` [F, n] (ordinary SFT's samples),
    ``pooled`` [F, 8, n / 8] (the intent model's, per intent), the logged trajectories' RFS [F], the feasible
    intents [F, 8] and the logged intent [F]; ``ks`` the K of P3 and P4 (P4 at the multiples of 8)."""
    p3 = {k: paired_margin(expected_best_of_k(ordinary, k), logged) for k in ks}
    p4 = {
        k: paired_margin(expected_best_pooled(pooled, k // NUM_INTENTS), expected_best_of_k(ordinary, k))
        for k in ks
        if k % NUM_INTENTS == 0
    }
    return {
        "P3": {k: {"mean": m, "stderr": e} for k, (m, e) in p3.items()},
        "P4": {k: {"mean": m, "stderr": e} for k, (m, e) in p4.items()},
        "P5_ordinary": float(within_group_spread(ordinary[:, :16]).median()),
        "P5_multi": float(within_group_spread(multi_intent_group(pooled, 2)).median()),
        "P6": float(other_maneuver_beats_ordinary(pooled, ordinary, feasible, logged_intent, 2).double().mean()),
    }


def _mean_std(xs: Sequence[float], digits: int = 3, unit: str = "") -> str:
    """Mean ± sample std over SFT seeds (the mean and "(one seed)" with one), ``unit`` after the numbers."""
    if len(xs) > 1:
        return f"{statistics.mean(xs):.{digits}f} ± {statistics.stdev(xs):.{digits}f}{unit}"
    return f"{statistics.mean(xs):.{digits}f}{unit} (one seed)"


def _beyond(margin: dict[str, float], sign: int) -> bool:
    """The margin lies beyond 2 SE on the side ``sign`` (+1 above 0, −1 below)."""
    return sign * margin["mean"] > 2 * margin["stderr"]


def premise_verdicts(r: dict[str, Any]) -> dict[str, str]:
    """Each premise against its design target (:data:`TARGETS`), in words."""
    seeds, k = r["seeds"], r["n"]
    n_seeds = len(seeds)
    p3_above = sum(_beyond(s["P3"][k], +1) for s in seeds)
    p4_above = sum(_beyond(s["P4"][k], +1) for s in seeds)
    p6 = [100 * s["P6"] for s in seeds]
    return {
        "P1": "met" if r["P1"] >= 0.40 else "missed",
        "P2": "met" if 7.5 <= r["P2"] <= 8.5 else "missed",
        "P3": "met" if p3_above == 0 else f"missed ({p3_above} of {n_seeds} seeds above 0 beyond 2 SE)",
        "P4": "met" if p4_above == n_seeds else f"missed ({n_seeds - p4_above} of {n_seeds} seeds not above 0)",
        "P5": "reported",
        "P6": "met" if statistics.mean(p6) >= 30 else "missed",
    }


def premise_markdown(r: dict[str, Any]) -> str:
    """The premise as Markdown: the summary table (with targets and verdicts) and the per-K margins."""
    seeds, k = r["seeds"], r["n"]
    verdict = premise_verdicts(r)

    def margins(key: str) -> str:
        return "; ".join(f"{s[key][k]['mean']:+.3f} ± {2 * s[key][k]['stderr']:.3f}" for s in seeds)

    rows = {
        "P1 raters prefer another maneuver ≥ 2 m away by ≥ 2 points": f"{100 * r['P1']:.1f}% of scenes",
        "P2 logged trajectory's RFS": f"{r['P2']:.3f}",
        f"P3 ordinary best-of-{k} − logged (per seed, ± 2 SE)": margins("P3"),
        f"P4 pooled intents − ordinary, K = {k} (per seed, ± 2 SE)": margins("P4"),
        "P5 within-group RFS std, ordinary vs multi-intent (16 samples)": (
            f"{_mean_std([s['P5_ordinary'] for s in seeds])} vs {_mean_std([s['P5_multi'] for s in seeds])}"
        ),
        "P6 a non-logged feasible intent's best sample beats the best of 16 ordinary": (
            _mean_std([100 * s["P6"] for s in seeds], digits=1, unit="%")
        ),
    }
    lines = [
        f"{r['held_out_scenes']} {'test' if r.get('split') == 'test' else 'held-out'} scenes "
        f"(benchmark version {r['benchmark'][0]}, content hash "
        f"`{r['benchmark'][1]}`), "
        f"{len(seeds)} SFT seed pair(s), N = {k} proposals per scene and strategy; a margin counts beyond two "
        "standard errors over scenes (P3, P4: ± two standard errors over scenes; P5, P6: mean ± sample std over "
        "seeds). Targets: what a benchmark with DIAL's premise shows (WOD-E2E, DIAL §4.2).",
        "",
        "| premise | measured | target | verdict |",
        "|---|---|---|---|",
    ]
    lines += [f"| {name} | {value} | {TARGETS[name[:2]]} | {verdict[name[:2]]} |" for name, value in rows.items()]
    lines += ["", "| K | P3: ordinary best-of-K − logged | P4: pooled intents − ordinary |", "|---|---|---|"]
    for kk in k_values(k):
        p3 = "; ".join(f"{s['P3'][kk]['mean']:+.3f} ± {2 * s['P3'][kk]['stderr']:.3f}" for s in seeds)
        p4 = "; ".join(f"{s['P4'][kk]['mean']:+.3f} ± {2 * s['P4'][kk]['stderr']:.3f}" for s in seeds if kk in s["P4"])
        lines.append(f"| {kk} | {p3} | {p4 or '–'} |")
    return "\n".join(lines) + "\n"
