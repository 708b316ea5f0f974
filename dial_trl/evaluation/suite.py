"""The report's evaluations of a set of trained checkpoints on the held-out pool: the proposal ceiling (DIAL
Figure 3), diversity at a common iteration (Table 3) and the galleries — cached (:class:`EvalCache`), timed, and
returned as plain data for :class:`dial_trl.evaluation.report.ReportInputs`."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Mapping, Sequence
from pathlib import Path

import torch
from tqdm import tqdm

from dial_trl import keys
from dial_trl.data import load_benchmark
from dial_trl.evaluation.adherence import Adherence, intent_adherence, plot_confusion
from dial_trl.evaluation.cache import EvalCache
from dial_trl.evaluation.ceiling import PerScene, k_values, proposal_ceiling, write_ceiling_outputs
from dial_trl.evaluation.diversity import diversity_metrics
from dial_trl.evaluation.plots import plot_gallery
from dial_trl.rewards.rfs import rater_feedback_score
from dial_trl.training import CHECKPOINT_DIR, LAST, policy_from_checkpoint, pool_held_out, sft_dataset

#: The CFG weight of the deployment decode (the recipes' ``eval.cfg_weight`` default), where adherence is shown.
DEPLOYMENT_WEIGHT = 1.5


@dataclasses.dataclass
class SuiteResults:
    per_scene: PerScene
    logged_scenes: torch.Tensor
    ks: list[int]
    diversity: dict[str, dict[str, list[float]]]
    adherence: dict[str, list[dict[float, Adherence]]]  # model id → one result per seed (weight → adherence)
    timings: dict[str, float | str]  # what this process spent ("cached" when it read everything back)
    eval_seconds: dict[str, float]  # what the evaluations cost when they ran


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
) -> SuiteResults:
    """Evaluate the intent SFT model, ordinary SFT and every GRPO run directory of ``variants`` (name → one run
    per seed) on the held-out pool of the SFT model's benchmark; writes the ceiling's and galleries' figures into
    ``out``."""
    policy, sft_payload = policy_from_checkpoint(sft_ckpt)
    uncond, _ = policy_from_checkpoint(uncond_ckpt)
    bench = load_benchmark(sft_dataset(sft_payload)[0], tuple(policy.image_keys))
    pool, held = bench.pool.frames, pool_held_out(bench)
    hpool = pool[held]
    logged_scenes = rater_feedback_score(
        hpool[keys.ACTION], hpool[keys.RATER_TRAJECTORIES], hpool[keys.RATER_SCORES], hpool[keys.INIT_SPEED].reshape(-1)
    ).score.double()
    n = best_of_k_samples
    ks = k_values(n)
    # What an evaluation depends on besides the checkpoints: the scenes it decodes and the decode itself.
    settings = {
        "benchmark": [bench.meta.get("benchmark_version"), bench.meta.get("content_hash")],
        "scenes": int(held.sum()),
        "num_steps": num_steps,
    }
    timings: dict[str, float | str] = {}
    t0 = time.perf_counter()
    per_scene: PerScene = {}
    none_run = None
    if "none" in variants:  # the plain Flow-GRPO control's proposals, NULL intent (its seed-0 last checkpoint)
        none_ckpt = variants["none"][0] / CHECKPOINT_DIR / LAST
        none_run = (policy_from_checkpoint(none_ckpt)[0], none_ckpt)
    if n:
        per_scene = proposal_ceiling(
            policy=policy,
            uncond=uncond,
            policy_ckpt=sft_ckpt,
            uncond_ckpt=uncond_ckpt,
            pool=hpool,
            n=n,
            num_steps=num_steps,
            cache=cache,
            settings=settings,
            none_run=none_run,
        )
        write_ceiling_outputs(per_scene, logged_scenes, ks, out)
    timings["eval-best-of-k"] = (time.perf_counter() - t0) if cache.computed else "cached"
    eval_seconds = {"eval-best-of-k": cache.seconds}
    t0, before = time.perf_counter(), cache.computed

    def diversity_of(ckpt: Path) -> dict[str, float]:
        model, payload = policy_from_checkpoint(ckpt)
        if payload.get("unconditional"):  # no intents: diversity from noise alone (a separate cache entry)
            return cache.get(
                "diversity-null",
                [ckpt],
                settings,
                lambda: diversity_metrics(model, hpool, num_steps, unconditional=True),
            )
        return cache.get("diversity", [ckpt], settings, lambda: diversity_metrics(model, hpool, num_steps))

    diversity = {"sft_init": {k: [v] for k, v in diversity_of(sft_ckpt).items()}}
    if "none" in variants:  # its starting point, for the control's row
        diversity["sft_uncond"] = {k: [v] for k, v in diversity_of(uncond_ckpt).items()}
    for name, dirs in tqdm(list(variants.items()), desc="diversity", unit="recipe"):
        ds = [diversity_of(d / CHECKPOINT_DIR / LAST) for d in dirs]
        diversity[name] = {k: [x[k] for x in ds] for k in ds[0]}
    timings["eval-diversity"] = (time.perf_counter() - t0) if cache.computed > before else "cached"
    eval_seconds["eval-diversity"] = cache.seconds - eval_seconds["eval-best-of-k"]

    t0, before = time.perf_counter(), cache.computed

    def adherence_of(ckpt: Path) -> dict[float, Adherence]:
        model = policy_from_checkpoint(ckpt)[0]
        state = cache.get(
            "adherence",
            [ckpt],
            settings,
            lambda: {w: a.to_state() for w, a in intent_adherence(model, hpool, num_steps=num_steps).items()},
        )
        return {w: Adherence.from_state(a) for w, a in state.items()}

    adherence = {"sft_init": [adherence_of(sft_ckpt)]}
    for name, dirs in tqdm(list(variants.items()), desc="adherence", unit="recipe"):
        if name != "none":
            adherence[name] = [adherence_of(d / CHECKPOINT_DIR / LAST) for d in dirs]
    timings["eval-adherence"] = (time.perf_counter() - t0) if cache.computed > before else "cached"
    eval_seconds["eval-adherence"] = cache.seconds - eval_seconds["eval-best-of-k"] - eval_seconds["eval-diversity"]
    if "multi" in adherence:
        plot_confusion(
            {
                "SFT init": adherence["sft_init"][0][DEPLOYMENT_WEIGHT],
                "multi (last)": adherence["multi"][0][DEPLOYMENT_WEIGHT],
            },
            str(out / "adherence_confusion.png"),
        )

    frames = torch.nonzero(held).reshape(-1)[:gallery_frames].tolist()
    plot_gallery(policy, pool, frames, out / "gallery_sft.png", num_steps=num_steps)
    if "multi" in variants:
        best_multi = policy_from_checkpoint(variants["multi"][0] / CHECKPOINT_DIR / "best.pt")[0]
        plot_gallery(best_multi, pool, frames, out / "gallery_multi_peak.png", num_steps=num_steps)
    return SuiteResults(per_scene, logged_scenes, ks, diversity, adherence, timings, eval_seconds)
