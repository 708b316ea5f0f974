"""The report's evaluations of a set of trained checkpoints on the held-out pool: the proposal ceiling (DIAL
Figure 3), diversity at a common iteration (Table 3) and the galleries — cached (:class:`EvalCache`), timed, and
returned as plain data for :class:`dial_trl.reproduce.report.ReportInputs`."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from tqdm import tqdm

from dial_trl import keys
from dial_trl.evaluation.adherence import Adherence, plot_confusion
from dial_trl.policy.guidance import ADAPTIVE_SLOPE, DEPLOYMENT_WEIGHT
from dial_trl.reproduce.cache import EvalCache
from dial_trl.reproduce.ceiling import PerScene, ceiling_tasks, k_values, proposal_ceiling, write_ceiling_outputs
from dial_trl.reproduce.plots import plot_gallery
from dial_trl.reproduce.tasks import EvalTask, warm_cache
from dial_trl.rewards.rfs import rater_feedback_score
from dial_trl.runtime.checkpoint import load_checkpoint
from dial_trl.runtime.datasets import benchmark_key, checkpoint_benchmark
from dial_trl.runtime.policy_io import policy_from_checkpoint
from dial_trl.runtime.run_dir import CHECKPOINT_DIR, LAST
from dial_trl.splits import pool_held_out


@dataclasses.dataclass
class SuiteResults:
    per_scene: PerScene
    logged_scenes: torch.Tensor
    ks: list[int]
    diversity: dict[str, dict[str, list[float]]]
    adherence: dict[str, list[dict[float, Adherence]]]  # model id → one result per seed (weight → adherence)
    timings: dict[str, float | str]  # what this process spent ("cached" when it read everything back)
    eval_seconds: dict[str, float]  # what the evaluations cost when they ran
    #: SFT ablation row → diversity metric → one value per seed (``sft_variants``; CFG off, like every row)
    sft_diversity: dict[str, dict[str, list[float]]] = dataclasses.field(default_factory=dict)
    #: model id (as ``adherence``) and SFT ablation row → one result per seed: adherence under the intent-adaptive
    #: weight at the deployment weight (:data:`~dial_trl.policy.guidance.ADAPTIVE_SLOPE`)
    adaptive: dict[str, list[Adherence]] = dataclasses.field(default_factory=dict)
    sft_adaptive: dict[str, list[Adherence]] = dataclasses.field(default_factory=dict)


@dataclasses.dataclass
class SuiteTasks:
    """The cached evaluations behind a report, by table: the proposal ceiling (curve → task), and per row (model
    id or SFT ablation row) one task per seed for diversity, adherence and adaptive adherence."""

    ceiling: dict[str, EvalTask]
    diversity: dict[str, list[EvalTask]]
    sft_diversity: dict[str, list[EvalTask]]
    adherence: dict[str, list[EvalTask]]
    adaptive: dict[str, list[EvalTask]]
    sft_adaptive: dict[str, list[EvalTask]]

    def everything(self) -> list[EvalTask]:
        """Every task, the long proposal scorings first (the order the worker pool computes them in)."""
        rows = (*self.diversity.values(), *self.adherence.values(), *self.sft_diversity.values())
        rows += (*self.adaptive.values(), *self.sft_adaptive.values())
        return [*self.ceiling.values(), *(t for ts in rows for t in ts)]


def suite_tasks(
    sft_ckpt: Path,
    uncond_ckpt: Path,
    last: Mapping[str, Sequence[Path]],
    sft_variants: Mapping[str, Sequence[Path]],
    *,
    n: int,
    settings: Mapping[str, Any],
) -> SuiteTasks:
    """The report's evaluations of the intent SFT model, ordinary SFT, each GRPO variant's last checkpoints
    (``last``: name → one per seed) and the SFT ablation's run directories; ``n`` proposals per scene (0: no
    ceiling)."""
    none_ckpt = last["none"][0] if "none" in last else None

    def diversity_task(ckpt: Path) -> EvalTask:  # no intents: diversity from noise alone (a separate entry)
        return EvalTask("diversity-null" if load_checkpoint(ckpt).get("unconditional") else "diversity", ckpt, settings)

    adaptive_settings = {**settings, "cfg_weight": DEPLOYMENT_WEIGHT, "cfg_slope": ADAPTIVE_SLOPE}

    def adaptive_task(ckpt: Path) -> EvalTask:
        return EvalTask("adherence-adaptive", ckpt, adaptive_settings)

    diversity = {"sft_init": [diversity_task(sft_ckpt)]}
    if none_ckpt is not None:  # its starting point, for the control's row
        diversity["sft_uncond"] = [diversity_task(uncond_ckpt)]
    diversity.update({name: [diversity_task(c) for c in ckpts] for name, ckpts in last.items()})
    intent_rows = {k: cs for k, cs in last.items() if k != "none"}  # the control has no intents to adhere to
    sft_last = {name: [d / CHECKPOINT_DIR / LAST for d in dirs] for name, dirs in sft_variants.items()}
    return SuiteTasks(
        ceiling=ceiling_tasks(sft_ckpt, uncond_ckpt, n, settings, none_ckpt) if n else {},
        diversity=diversity,
        sft_diversity={name: [diversity_task(c) for c in cs] for name, cs in sft_last.items()},
        adherence={
            "sft_init": [EvalTask("adherence", sft_ckpt, settings)],
            **{k: [EvalTask("adherence", c, settings) for c in cs] for k, cs in intent_rows.items()},
        },
        adaptive={
            "sft_init": [adaptive_task(sft_ckpt)],
            **{k: [adaptive_task(c) for c in cs] for k, cs in intent_rows.items()},
        },
        sft_adaptive={name: [adaptive_task(c) for c in cs] for name, cs in sft_last.items()},
    )


@dataclasses.dataclass
class HeldOut:
    """The held-out scenes a report evaluates on, and the two SFT models: the intent model's benchmark pool, its
    held-out mask and frames, the logged trajectories' RFS per scene, and the cache settings every evaluation of
    these scenes shares (what it depends on besides its checkpoint: the data, the scenes, the decode)."""

    policy: Any
    uncond: Any
    pool: Any
    held: torch.Tensor
    held_pool: Any
    logged_scenes: torch.Tensor
    settings: dict[str, Any]

    @classmethod
    def of(cls, sft_ckpt: Path, uncond_ckpt: Path, num_steps: int) -> HeldOut:
        policy, sft_payload = policy_from_checkpoint(sft_ckpt)
        uncond, _ = policy_from_checkpoint(uncond_ckpt)
        bench = checkpoint_benchmark(sft_payload, tuple(policy.image_keys))
        pool, held = bench.pool.frames, pool_held_out(bench)
        held_pool = pool[held]
        logged_scenes = rater_feedback_score(
            held_pool[keys.ACTION],
            held_pool[keys.RATER_TRAJECTORIES],
            held_pool[keys.RATER_SCORES],
            held_pool[keys.INIT_SPEED].reshape(-1),
        ).score.double()
        settings = {
            "benchmark": benchmark_key(bench),  # the data files as they are now: an edit is a new entry
            "scenes": int(held.sum()),
            "num_steps": num_steps,
        }
        return cls(policy, uncond, pool, held, held_pool, logged_scenes, settings)


def diversity_per_seed(
    tasks: Mapping[str, Sequence[EvalTask]], cache: EvalCache, pool: Any, desc: str
) -> dict[str, dict[str, list[float]]]:
    """Row → diversity metric → one value per seed, read from the cache (computed where missing)."""
    out = {}
    for name, ts in tqdm(list(tasks.items()), desc=desc, unit="row"):
        ds = [t.get(cache, None, pool) for t in ts]
        out[name] = {k: [x[k] for x in ds] for k in ds[0]}
    return out


def adherence_per_seed(
    tasks: SuiteTasks, cache: EvalCache, pool: Any
) -> tuple[dict[str, list[dict[float, Adherence]]], dict[str, list[Adherence]], dict[str, list[Adherence]]]:
    """(adherence per weight, adaptive adherence, the SFT ablation's adaptive adherence), row → one per seed."""
    adherence = {
        name: [{w: Adherence.from_state(a) for w, a in t.get(cache, None, pool).items()} for t in ts]
        for name, ts in tqdm(list(tasks.adherence.items()), desc="adherence", unit="recipe")
    }
    adaptive, sft_adaptive = (
        {name: [Adherence.from_state(t.get(cache, None, pool)) for t in ts] for name, ts in group.items()}
        for group in (tasks.adaptive, tasks.sft_adaptive)
    )
    return adherence, adaptive, sft_adaptive


def draw_figures(
    data: HeldOut,
    adherence: Mapping[str, Sequence[Mapping[float, Adherence]]],
    variants: Mapping[str, Sequence[Path]],
    *,
    gallery_frames: int,
    num_steps: int,
    out: Path,
) -> None:
    """Into ``out``: the intent confusion matrices of the SFT model and the multi-intent run at the deployment
    weight, the SFT model's decodes on the first ``gallery_frames`` held-out frames and the multi-intent run's
    peak's."""
    if "multi" in adherence:
        plot_confusion(
            {
                "SFT init": adherence["sft_init"][0][DEPLOYMENT_WEIGHT],
                "multi (last)": adherence["multi"][0][DEPLOYMENT_WEIGHT],
            },
            str(out / "adherence_confusion.png"),
        )
    frames = torch.nonzero(data.held).reshape(-1)[:gallery_frames].tolist()
    plot_gallery(data.policy, data.pool, frames, out / "gallery_sft.png", num_steps=num_steps)
    if "multi" in variants:
        best_multi = policy_from_checkpoint(variants["multi"][0] / CHECKPOINT_DIR / "best.pt")[0]
        plot_gallery(best_multi, data.pool, frames, out / "gallery_multi_peak.png", num_steps=num_steps)


def evaluate_checkpoints(
    *,
    sft_ckpt: Path,
    uncond_ckpt: Path,
    variants: Mapping[str, Sequence[Path]],
    best_of_k_samples: int,
    num_steps: int,
    gallery_frames: int,
    cache: EvalCache,
    out: Path,
    jobs: int = 1,
    sft_variants: Mapping[str, Sequence[Path]] | None = None,
    launcher: Any = None,
) -> SuiteResults:
    """Evaluate the intent SFT model, ordinary SFT and every GRPO run directory of ``variants`` (name → one run
    per seed) on the held-out pool of the SFT model's benchmark; writes the ceiling's and galleries' figures into
    ``out``. ``jobs`` > 1 first computes the evaluations the cache lacks in that many worker processes
    (:func:`dial_trl.reproduce.tasks.warm_cache`; equal to the sequential results to float round-off); their wall
    time is the ``eval-workers`` timing, and the stages they served read ``workers``. ``sft_variants`` (SFT
    ablation row → one run directory per seed) adds the diversity of those final checkpoints (their adherence and
    RFS are in their own evaluation logs). ``launcher``: a submitit launcher computes the missing evaluations as
    cluster jobs instead, one job each (:func:`~dial_trl.reproduce.tasks.warm_cache`)."""
    data = HeldOut.of(sft_ckpt, uncond_ckpt, num_steps)
    held_pool, n = data.held_pool, best_of_k_samples
    ks = k_values(n)
    last = {name: [d / CHECKPOINT_DIR / LAST for d in dirs] for name, dirs in variants.items()}
    none_ckpt = last["none"][0] if "none" in last else None  # the plain control's NULL proposals (its seed 0)
    tasks = suite_tasks(sft_ckpt, uncond_ckpt, last, sft_variants or {}, n=n, settings=data.settings)
    warmed = warm_cache(tasks.everything(), cache, held_pool, jobs=jobs, launcher=launcher)  # long ones first
    timings: dict[str, float | str] = {}
    if warmed["computed"]:
        timings["eval-workers"] = warmed["seconds"]

    def stage_timing(t0: float, before: int, prefix: str) -> float | str:
        if any(what.startswith(prefix) for what in warmed["computed"]):
            return "workers"
        return (time.perf_counter() - t0) if cache.computed > before else "cached"

    t0 = time.perf_counter()
    per_scene: PerScene = {}
    if n:
        none_run = (policy_from_checkpoint(none_ckpt)[0], none_ckpt) if none_ckpt is not None else None
        per_scene = proposal_ceiling(
            policy=data.policy,
            uncond=data.uncond,
            policy_ckpt=sft_ckpt,
            uncond_ckpt=uncond_ckpt,
            pool=held_pool,
            n=n,
            num_steps=num_steps,
            cache=cache,
            settings=data.settings,
            none_run=none_run,
        )
        write_ceiling_outputs(per_scene, data.logged_scenes, ks, out)
    timings["eval-best-of-k"] = stage_timing(t0, 0, "proposals-")
    eval_seconds = {"eval-best-of-k": cache.seconds}

    t0, before = time.perf_counter(), cache.computed
    diversity = diversity_per_seed(tasks.diversity, cache, held_pool, "diversity")
    sft_diversity = diversity_per_seed(tasks.sft_diversity, cache, held_pool, "diversity (SFT ablation)")
    timings["eval-diversity"] = stage_timing(t0, before, "diversity")
    eval_seconds["eval-diversity"] = cache.seconds - eval_seconds["eval-best-of-k"]

    t0, before = time.perf_counter(), cache.computed
    adherence, adaptive, sft_adaptive = adherence_per_seed(tasks, cache, held_pool)
    timings["eval-adherence"] = stage_timing(t0, before, "adherence")
    eval_seconds["eval-adherence"] = cache.seconds - eval_seconds["eval-best-of-k"] - eval_seconds["eval-diversity"]
    draw_figures(data, adherence, variants, gallery_frames=gallery_frames, num_steps=num_steps, out=out)
    return SuiteResults(
        per_scene,
        data.logged_scenes,
        ks,
        diversity,
        adherence,
        timings,
        eval_seconds,
        sft_diversity,
        adaptive,
        sft_adaptive,
    )
