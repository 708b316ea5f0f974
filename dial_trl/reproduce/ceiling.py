"""The proposal ceiling (DIAL Figure 3): expected best-of-K standard RFS of each proposal strategy, per scene.

For every held-out scene, N ODE proposals per strategy are scored once (cached); the unbiased order-statistic
estimate E[max of K of N] is then read off for every K (:func:`dial_trl.evaluation.best_of_k.expected_best_of_k`).
Curves: ordinary SFT (NULL intent), the four per-sample intent strategies of the intent model, and 8-intent
pooling (K/8 draws per intent). Results stay per scene so that claims are judged against the scene-sampling noise
(:func:`paired_margin`).
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict
from tqdm import tqdm

from dial_trl.evaluation.best_of_k import expected_best_of_k, expected_best_pooled, paired_margin
from dial_trl.intents import NUM_INTENTS
from dial_trl.policy.model import FlowPolicy
from dial_trl.reproduce.cache import EvalCache
from dial_trl.reproduce.plots import plot_best_of_k
from dial_trl.reproduce.tasks import EvalTask

#: Curve identifiers → display labels (labels appear in figures, tables and best_of_k.json; code uses the ids).
CURVE_LABELS = {
    "uncond": "sft-uncond (ordinary SFT)",
    "gt": "intent/gt",
    "predicted": "intent/predicted",
    "top_rater": "intent/top_rater",
    "random": "intent/random",
    "pooled": "intent/pooled (8 x n)",
    "grpo_none": "grpo/none (Flow-GRPO on ordinary SFT, NULL)",
}
#: The per-sample intent strategies (one intent per proposal).
SINGLE_CURVES = ("gt", "predicted", "top_rater", "random")
#: The K grid of the curves (those ≤ N are used).
K_GRID = (1, 2, 4, 8, 16, 32, 64, 128)

PerScene = dict[str, dict[int, torch.Tensor | None]]


def k_values(n: int) -> list[int]:
    return [k for k in K_GRID if k <= n]


def ceiling_tasks(
    policy_ckpt: Path, uncond_ckpt: Path, n: int, settings: Mapping[str, Any], none_ckpt: Path | None = None
) -> dict[str, EvalTask]:
    """Curve id → the cached proposal scoring behind it (``pooled``: the intent model's 8-intent pool)."""
    settings = {**settings, "n": n}
    tasks = {"uncond": EvalTask("proposals-unconditional", uncond_ckpt, settings)}
    tasks.update({s: EvalTask(f"proposals-{s}", policy_ckpt, settings) for s in SINGLE_CURVES})
    if none_ckpt is not None:  # the plain Flow-GRPO control: NULL-intent proposals of its trained checkpoint
        tasks["grpo_none"] = EvalTask("proposals-unconditional", none_ckpt, settings)
    tasks["pooled"] = EvalTask("proposals-pooled", policy_ckpt, settings)
    return tasks


def proposal_ceiling(
    *,
    policy: FlowPolicy,
    uncond: FlowPolicy,
    policy_ckpt: Path,
    uncond_ckpt: Path,
    pool: TensorDict,
    n: int,
    num_steps: int,
    cache: EvalCache,
    settings: Mapping[str, Any],
    none_run: tuple[FlowPolicy, Path] | None = None,
) -> PerScene:
    """Per-scene expected best-of-K ``{curve id: {K: [F] or None}}`` (``None`` where the pooled curve has no
    equal-budget point: K not a multiple of 8). ``none_run`` (policy, checkpoint) of the ``none`` GRPO control adds
    its NULL-intent curve. ``settings`` must hold ``num_steps`` (the ODE steps of every decode)."""
    if settings.get("num_steps") != num_steps:
        raise ValueError(f"settings {dict(settings)} do not record num_steps = {num_steps}")
    ks = k_values(n)
    tasks = ceiling_tasks(policy_ckpt, uncond_ckpt, n, settings, none_run[1] if none_run is not None else None)
    models = {"uncond": uncond, "grpo_none": none_run[0] if none_run is not None else None}
    per_scene: PerScene = {}
    for curve, task in tqdm(tasks.items(), desc="best-of-K proposals", unit="strategy"):
        scores = task.get(cache, models.get(curve, policy), pool)
        if curve == "pooled":
            pooled = scores.reshape(-1, NUM_INTENTS, n // NUM_INTENTS)
            per_scene[curve] = {
                k: expected_best_pooled(pooled, k // NUM_INTENTS) if k >= NUM_INTENTS and k % NUM_INTENTS == 0 else None
                for k in ks
            }
        else:
            per_scene[curve] = {k: expected_best_of_k(scores, k) for k in ks}
    return per_scene


def curve_means(per_scene: PerScene) -> dict[str, dict[int, float]]:
    """Mean over scenes of each curve's per-scene values (NaN where a curve has no point at that K)."""
    return {
        c: {k: float(v.mean()) if v is not None else float("nan") for k, v in by_k.items()}
        for c, by_k in per_scene.items()
    }


def write_ceiling_outputs(per_scene: PerScene, logged_scenes: torch.Tensor, ks: Sequence[int], out: Path) -> None:
    """``best_of_k.png`` (levels), ``best_of_k_margin.png`` (margin over the logged trajectory, ±2 SE over
    scenes), ``best_of_k.json`` and ``best_of_k.csv`` in ``out``; keys in the files are display labels."""
    label = CURVE_LABELS.get
    curves = {label(c, c): list(v.values()) for c, v in curve_means(per_scene).items()}
    stderr = {
        label(c, c): [paired_margin(v, 0.0)[1] if v is not None else float("nan") for v in by_k.values()]
        for c, by_k in per_scene.items()
    }
    margins = {
        label(c, c): {k: paired_margin(v, logged_scenes) for k, v in by_k.items() if v is not None}
        for c, by_k in per_scene.items()
    }
    logged = float(logged_scenes.mean())
    plot_best_of_k(curves, ks, logged, out / "best_of_k.png")
    plot_best_of_k(
        {lbl: [mk[k][0] if k in mk else float("nan") for k in ks] for lbl, mk in margins.items()},
        ks,
        0.0,
        out / "best_of_k_margin.png",
        title="Best-of-K minus the logged trajectory, scene by scene",
        stderr={lbl: [mk[k][1] if k in mk else float("nan") for k in ks] for lbl, mk in margins.items()},
        ylabel="mean over scenes of E[best-of-K] − logged RFS",
        reference="logged trajectory",
    )
    (out / "best_of_k.json").write_text(
        json.dumps(
            {
                "K": list(ks),
                "logged_rfs": logged,
                "curves": {lbl: dict(zip(ks, ys, strict=True)) for lbl, ys in curves.items()},
                "stderr": {lbl: dict(zip(ks, ys, strict=True)) for lbl, ys in stderr.items()},
                "margin_vs_logged": {
                    lbl: {k: {"mean": m, "stderr": e} for k, (m, e) in mk.items()} for lbl, mk in margins.items()
                },
            },
            indent=1,
        )
    )
    with (out / "best_of_k.csv").open("w") as f:
        f.write("curve," + ",".join(f"K={k}" for k in ks) + "\n")
        for lbl, ys in curves.items():
            f.write(f"{lbl}," + ",".join(f"{y:.4f}" for y in ys) + "\n")
