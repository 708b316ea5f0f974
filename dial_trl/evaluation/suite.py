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
from dial_trl.evaluation.cache import EvalCache
from dial_trl.evaluation.ceiling import PerScene, k_values, proposal_ceiling, write_ceiling_outputs
from dial_trl.evaluation.diversity import diversity_metrics
from dial_trl.evaluation.plots import plot_gallery
from dial_trl.rewards.rfs import rater_feedback_score
from dial_trl.training import CHECKPOINT_DIR, LAST, policy_from_checkpoint, pool_held_out, sft_dataset


@dataclasses.dataclass
class SuiteResults:
    per_scene: PerScene
    logged_scenes: torch.Tensor
    ks: list[int]
    diversity: dict[str, dict[str, list[float]]]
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
        )
        write_ceiling_outputs(per_scene, logged_scenes, ks, out)
    timings["eval-best-of-k"] = (time.perf_counter() - t0) if cache.computed else "cached"
    eval_seconds = {"eval-best-of-k": cache.seconds}
    t0, before = time.perf_counter(), cache.computed

    def diversity_of(ckpt: Path) -> dict[str, float]:
        return cache.get(
            "diversity", [ckpt], settings, lambda: diversity_metrics(policy_from_checkpoint(ckpt)[0], hpool, num_steps)
        )

    diversity = {"sft_init": {k: [v] for k, v in diversity_of(sft_ckpt).items()}}
    for name, dirs in tqdm(list(variants.items()), desc="diversity", unit="recipe"):
        ds = [diversity_of(d / CHECKPOINT_DIR / LAST) for d in dirs]
        diversity[name] = {k: [x[k] for x in ds] for k in ds[0]}
    timings["eval-diversity"] = (time.perf_counter() - t0) if cache.computed > before else "cached"
    eval_seconds["eval-diversity"] = cache.seconds - eval_seconds["eval-best-of-k"]

    frames = torch.nonzero(held).reshape(-1)[:gallery_frames].tolist()
    plot_gallery(policy, pool, frames, out / "gallery_sft.png", num_steps=num_steps)
    if "multi" in variants:
        best_multi = policy_from_checkpoint(variants["multi"][0] / CHECKPOINT_DIR / "best.pt")[0]
        plot_gallery(best_multi, pool, frames, out / "gallery_multi_peak.png", num_steps=num_steps)
    return SuiteResults(per_scene, logged_scenes, ks, diversity, timings, eval_seconds)
