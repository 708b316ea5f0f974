"""Run the trainings the paper's claims need, one after another, and write reports/<name>/report.md.

    python recipes/report.py --preset quick    # the README main job: 1 seed, multi vs 4 single-intent recipes
    python recipes/report.py --preset full     # 3 seeds, + reward ablation (Table 4) and S sweep (Figure 4)
    python recipes/report.py --preset smoke    # seconds, on the smoke benchmark (tests)

Every training is a separate `recipes/sft.py` / `recipes/grpo_multi_intent.py` process; a finished run is reused
and an interrupted one resumed, so rerunning the driver continues where it stopped. Then the evaluation (best-of-K
ceilings, diversity, training curves, gallery) runs in this process and the report is written with its figures.
"""

from __future__ import annotations

from dial_trl.threads import set_wait_policy  # isort: skip

set_wait_policy()  # before torch loads: OpenMP reads its wait policy once (dial_trl/threads.py)

import dataclasses
import hashlib
import json
import shlex
import subprocess
import sys
import time
from pathlib import Path

import torch
from tqdm import tqdm

from dial_trl import keys
from dial_trl.checkpoint import load_checkpoint, save_checkpoint
from dial_trl.config import config_dict, option, parse_config
from dial_trl.data import load_benchmark
from dial_trl.evaluation.best_of_k import expected_best_of_k, expected_best_pooled, paired_margin
from dial_trl.evaluation.diversity import diversity_metrics, score_proposals, strategy_proposals
from dial_trl.evaluation.plots import markdown_table, mean_spread, plot_best_of_k, plot_curves, plot_gallery
from dial_trl.intents import NUM_INTENTS
from dial_trl.rewards.rfs import REWARD_VARIANTS, rater_feedback_score
from dial_trl.run_dir import atomic_write_text
from dial_trl.training import (
    CHECKPOINT_DIR,
    LAST,
    MACHINES,
    MetricLogger,
    describe_machine,
    machine_info,
    policy_from_checkpoint,
    pool_held_out,
    read_metrics,
    sft_dataset,
)
from recipes.grpo_multi_intent import PRESETS_DIR as GRPO_PRESETS
from recipes.grpo_multi_intent import GRPOConfig
from recipes.sft import PRESETS_DIR as SFT_PRESETS
from recipes.sft import SFTConfig

SINGLE = ("gt", "predicted", "top_rater", "random")


@dataclasses.dataclass
class ReportConfig:
    preset: str = option("default", "the preset these values started from (recorded; set it with --preset)")
    name: str = option("quick", "report name: <reports-root>/<name>/report.md")
    reports_root: str = option("reports", "where reports are written")
    sft_args: tuple[str, ...] = option((), "extra arguments for both SFT runs, e.g. '[--optim.steps, 2000]'")
    grpo_args: tuple[str, ...] = option((), "extra arguments for every GRPO run")
    sft_preset: str = option("default", "recipes/sft.py preset of the intent model ('baseline' variant is derived)")
    runs_root: str = option("runs", "where trainings write their run directories")
    run_prefix: str = option(
        "auto", "run-directory prefix; 'auto': none for 'quick' (the README's runs), else '<name>-'"
    )
    seeds: tuple[int, ...] = option((0,), "GRPO seeds for the multi- vs single-intent comparison")
    strategies: tuple[str, ...] = option(("multi", *SINGLE), "GRPO strategies to compare")
    reward_variants: tuple[str, ...] = option((), "DIAL Table 4 rows to train (multi, seed 0); main is 'multi'")
    samples_per_intent: tuple[int, ...] = option((), "S sweep at C = 8 (DIAL Figure 4); S = 2 is the main run")
    best_of_k_samples: int = option(64, "N samples per held-out scene for the best-of-K curves (K <= N)")
    gallery_frames: int = option(4, "held-out frames in the gallery")
    num_steps: int = option(10, "ODE steps of every evaluation decode")
    wandb: bool = option(
        True,
        "log the report's figures and galleries to W&B as images (offline unless WANDB_MODE "
        "is set; files under <runs_root>/report-wandb/<name>)",
    )


PRESETS_DIR = Path(__file__).resolve().parent / "configs" / "report"


def run_recipe(script: str, run_dir: Path, args: list[str], done: callable, data: Path) -> float:
    """Run a recipe into ``run_dir`` unless it already finished; resume it if it was interrupted.

    A run is reused or resumed only if it was trained on the data now at ``data`` (same content hash): runs made
    from an older or different build are never mixed into a report; the error says how to proceed.
    """
    last = run_dir / CHECKPOINT_DIR / LAST
    if last.exists():
        payload = load_checkpoint(last)
        meta = Path(data) / "benchmark.json"
        current = json.loads(meta.read_text()).get("content_hash") if meta.exists() else None
        if payload.get("dataset_hash") != current:
            raise SystemExit(
                f"[report] {run_dir} was trained on other data (content hash "
                f"{payload.get('dataset_hash')}) than {data} holds now ({current}): move {run_dir} "
                "away to retrain it, or use another --run-prefix"
            )
        if done(payload):
            print(f"[report] reusing finished run {run_dir}")
            return 0.0
    cmd = [sys.executable, f"recipes/{script}", *args, "--run.dir", str(run_dir)]
    cmd += ["--run.resume", "true"] if last.exists() else []
    print("[report] $ " + " ".join(cmd[1:]), flush=True)
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True)
    return time.perf_counter() - t0


class EvalCache:
    """Evaluation results on disk, keyed by the checkpoints' bytes and the settings (benchmark build, scenes, steps).

    Rewriting a report (a new table, a fixed caption) then costs seconds instead of re-decoding every model; a new
    or retrained checkpoint has a different hash and is evaluated afresh. Next to each entry a small JSON records
    how long the evaluation took when it ran, so a report written from the cache still shows what it cost.
    """

    def __init__(self, root: Path) -> None:
        self.root = root
        self._digests: dict[Path, str] = {}
        self.computed = 0  # evaluations run (not read back) by this process
        self.seconds = 0.0  # what the evaluations used so far cost when they ran (computed now or recorded)

    def digest(self, ckpt: Path) -> str:
        if ckpt not in self._digests:
            self._digests[ckpt] = hashlib.sha256(ckpt.read_bytes()).hexdigest()[:16]
        return self._digests[ckpt]

    def get(self, what: str, ckpts: list[Path], settings: dict, compute: callable):  # noqa: ANN201
        key = json.dumps({"what": what, "ckpts": [self.digest(c) for c in ckpts], **settings}, sort_keys=True)
        path = self.root / f"{what}-{hashlib.sha256(key.encode()).hexdigest()[:20]}.pt"
        stamp = path.with_suffix(".json")
        if path.exists():
            try:
                value = torch.load(path, weights_only=True)
                recorded = json.loads(stamp.read_text())["seconds"] if stamp.exists() else 0.0
            except Exception as err:  # a damaged entry (killed writer, disk trouble): drop it and recompute
                print(
                    f"[report] dropping damaged evaluation-cache entry {path.name} ({type(err).__name__}); "
                    "recomputing it"
                )
                path.unlink(missing_ok=True)
                stamp.unlink(missing_ok=True)
            else:
                self.seconds += recorded
                return value
        t0 = time.perf_counter()
        value = compute()
        seconds = time.perf_counter() - t0
        self.computed += 1
        self.seconds += seconds
        self.root.mkdir(parents=True, exist_ok=True)
        save_checkpoint(path, value)  # atomic: a kill mid-write leaves no entry
        atomic_write_text(stamp, json.dumps({"seconds": round(seconds, 2), "key": json.loads(key)}))
        return value


def peak(rows: list[dict]) -> dict:
    evals = _held(rows)
    best = max(evals, key=lambda r: r["eval/rfs/held_out"])
    return {"init": evals[0], "peak": best}


def main(argv: list[str] | None = None) -> Path:
    cfg: ReportConfig = parse_config(ReportConfig, argv, presets_dir=PRESETS_DIR, description=__doc__)
    invocation = shlex.join(["python", "recipes/report.py", *(sys.argv[1:] if argv is None else argv)])
    out = Path(cfg.reports_root) / cfg.name
    out.mkdir(parents=True, exist_ok=True)
    root = Path(cfg.runs_root)
    commands, timings = [], {}

    # 1. SFT: intent-conditioned and ordinary (no intents).
    prefix = cfg.run_prefix if cfg.run_prefix != "auto" else ("" if cfg.name == "quick" else f"{cfg.name}-")
    sft_dirs = {"intent": root / "sft" / f"{prefix}default", "uncond": root / "sft" / f"{prefix}default-uncond"}
    for kind, d in sft_dirs.items():
        args = [
            "--preset",
            cfg.sft_preset,
            *(["--loss.unconditional", "true"] if kind == "uncond" else []),
            *cfg.sft_args,
        ]
        sft_cfg = parse_config(SFTConfig, args, presets_dir=SFT_PRESETS)
        want, data = sft_cfg.optim.steps, Path(sft_cfg.data.dataset)
        timings[f"sft-{kind}"] = run_recipe("sft.py", d, args, lambda p, w=want: p["step"] >= w, data)
        commands.append(f"python recipes/sft.py {' '.join(args)} --run.dir {d}")
    sft_ckpt = sft_dirs["intent"] / CHECKPOINT_DIR / LAST

    # 2. GRPO variants.
    variants: dict[str, list[Path]] = {}
    jobs: list[tuple[str, int, list[str]]] = []
    for strategy in cfg.strategies:
        for seed in cfg.seeds:
            jobs.append((strategy, seed, ["--groups.strategy", strategy, "--seed", str(seed)]))
    for rv in cfg.reward_variants:
        jobs.append((f"reward-{rv}", 0, ["--reward.variant", rv]))
    for s in cfg.samples_per_intent:
        jobs.append((f"S{s}", 0, ["--groups.group_size", str(NUM_INTENTS * s)]))  # C = 8, K = 8·S
    for name, seed, extra in jobs:
        d = root / "grpo" / f"{prefix}{name}-s{seed}"
        args = ["--init.sft_checkpoint", str(sft_ckpt), *extra, *cfg.grpo_args, "--run.wandb", "false"]
        iters = parse_config(GRPOConfig, args, presets_dir=GRPO_PRESETS).optim.iterations
        timings[f"grpo-{name}-s{seed}"] = run_recipe(
            "grpo_multi_intent.py", d, args, lambda p, w=iters: p["iteration"] >= w, data
        )
        commands.append(f"python recipes/grpo_multi_intent.py {' '.join(args)} --run.dir {d}")
        variants.setdefault(name, []).append(d)

    # 3. Evaluation on the held-out split.
    uncond_ckpt = sft_dirs["uncond"] / CHECKPOINT_DIR / LAST
    policy, sft_payload = policy_from_checkpoint(sft_ckpt)
    uncond, _ = policy_from_checkpoint(uncond_ckpt)
    bench = load_benchmark(sft_dataset(sft_payload)[0], tuple(policy.image_keys))
    pool, held = bench.pool.frames, pool_held_out(bench)
    hpool = pool[held]
    logged_scenes = rater_feedback_score(
        hpool[keys.ACTION], hpool[keys.RATER_TRAJECTORIES], hpool[keys.RATER_SCORES], hpool[keys.INIT_SPEED].reshape(-1)
    ).score.double()
    logged = logged_scenes.mean().item()
    n = cfg.best_of_k_samples
    ks = [k for k in (1, 2, 4, 8, 16, 32, 64, 128) if k <= n]
    bok, per_scene = {}, {}
    t0 = time.perf_counter()
    cache = EvalCache(root / "eval-cache")
    # What an evaluation depends on besides the checkpoints: the scenes it decodes and the decode itself.
    settings = {
        "benchmark": [bench.meta.get("benchmark_version"), bench.meta.get("content_hash")],
        "scenes": int(held.sum()),
        "num_steps": cfg.num_steps,
    }
    if n:
        per_scene = best_of_k_section(
            cfg, policy, uncond, hpool, ks, logged_scenes, out, cache, settings, sft_ckpt, uncond_ckpt
        )
        bok = curve_means(per_scene)
    timings["eval-best-of-k"] = (time.perf_counter() - t0) if cache.computed else "cached"
    eval_seconds = {"eval-best-of-k": cache.seconds}
    t0, before = time.perf_counter(), cache.computed

    def diversity_of(ckpt: Path) -> dict[str, float]:
        return cache.get(
            "diversity",
            [ckpt],
            settings,
            lambda: diversity_metrics(policy_from_checkpoint(ckpt)[0], hpool, cfg.num_steps),
        )

    diversity = {"SFT init (no RL)": diversity_of(sft_ckpt)}
    for name, dirs in tqdm(list(variants.items()), desc="diversity", unit="recipe"):
        ds = [diversity_of(d / CHECKPOINT_DIR / LAST) for d in dirs]
        diversity[name] = {k: [x[k] for x in ds] for k in ds[0]}
    timings["eval-diversity"] = (time.perf_counter() - t0) if cache.computed > before else "cached"
    eval_seconds["eval-diversity"] = cache.seconds - eval_seconds["eval-best-of-k"]

    sft_rows = {k: read_metrics(d) for k, d in sft_dirs.items()}
    plot_curves(
        {
            f"SFT {k}": (
                [r["step"] for r in rows if "losses/flow" in r],
                [r["losses/flow"] for r in rows if "losses/flow" in r],
            )
            for k, rows in sft_rows.items()
        },
        out / "sft_loss.png",
        "flow-matching loss",
        "Stage-1 training loss",
        xlabel="SFT step",
        logy=True,
    )
    runs = {name: [read_metrics(d) for d in dirs] for name, dirs in variants.items()}
    curves_held, curves_split = {}, {}
    for name, rows_list in runs.items():
        if name in cfg.strategies:
            label = name if len(rows_list) == 1 else f"{name} (mean of {len(rows_list)} seeds)"
            curves_held[label] = seed_mean_curve(rows_list, "eval/rfs/held_out")
            curves_split[f"{name} held-out"] = curves_held[label]
            curves_split[f"{name} RL-train"] = seed_mean_curve(rows_list, "eval/rfs/rl_train")
    seeds_txt = f"mean over seeds {list(cfg.seeds)}" if len(cfg.seeds) > 1 else f"seed {cfg.seeds[0]}"
    plot_curves(curves_held, out / "training_curves.png", "held-out RFS", f"Held-out RFS during GRPO ({seeds_txt})")
    colours = {name: f"C{i}" for i, name in enumerate(cfg.strategies)}
    plot_curves(
        curves_split,
        out / "train_vs_held.png",
        "RFS",
        f"RL-train split (dashed) vs held-out (solid), {seeds_txt}",
        styles={
            k: {"color": colours[k.rsplit(" ", 1)[0]], "ls": "--" if k.endswith("RL-train") else "-"}
            for k in curves_split
        },
    )
    frames = torch.nonzero(held).reshape(-1)[: cfg.gallery_frames].tolist()
    plot_gallery(policy, pool, frames, out / "gallery_sft.png", num_steps=cfg.num_steps)
    if "multi" in variants:
        best_multi = variants["multi"][0] / CHECKPOINT_DIR / "best.pt"
        plot_gallery(
            policy_from_checkpoint(best_multi)[0], pool, frames, out / "gallery_multi_peak.png", num_steps=cfg.num_steps
        )
    machines = training_machines([*sft_dirs.values(), *(d for dirs in variants.values() for d in dirs)])
    write_report(
        out,
        cfg,
        invocation,
        runs,
        diversity,
        bok,
        ks,
        logged,
        commands,
        timings,
        sft_rows,
        eval_seconds,
        machines,
        {**per_scene, "logged": logged_scenes} if per_scene else {},
    )
    print(f"[report] wrote {(out / 'report.md').resolve()}")
    log_report_to_wandb(cfg, out, root / "report-wandb" / cfg.name)
    return out / "report.md"


def log_report_to_wandb(cfg: ReportConfig, out: Path, run_dir: Path) -> None:
    """The report's figures and galleries as W&B images (one run per report, offline unless WANDB_MODE says
    otherwise; its files live under the runs root, never in reports/), with the report text as a summary field."""
    if not cfg.wandb:
        return
    run_dir.mkdir(parents=True, exist_ok=True)
    logger = MetricLogger(run_dir, f"report-{cfg.name}", config_dict(cfg), use_wandb=True, group=cfg.name)
    logger.log_images(0, {f"report/{p.stem}": p for p in sorted(out.glob("*.png"))})
    logger.close()
    if logger.mode != "disabled":
        print(f"[report] figures logged to W&B ({logger.mode}) under {run_dir / 'wandb'}")


def best_of_k_section(
    cfg,
    policy,
    uncond,
    hpool,
    ks,
    logged_scenes,
    out,
    cache,
    settings,
    ckpt,  # noqa: ANN001
    uncond_ckpt,
) -> dict[str, dict[int, torch.Tensor | None]]:  # noqa: ANN001
    """Figure 3: curves for ordinary SFT, the four per-sample strategies and 8-intent pooling (+ CSV/JSON/PNG).

    Returns each curve's per-scene expected best-of-K [F] for every K (``None`` where the pooled curve has no
    equal-budget point), so claims can be judged against the scene-sampling noise.
    """
    n = cfg.best_of_k_samples
    per_scene: dict[str, dict[int, torch.Tensor | None]] = {}
    settings = {**settings, "n": n}

    def scores_of(model, model_ckpt, strategy):  # noqa: ANN001, ANN202
        return cache.get(
            f"proposals-{strategy}",
            [model_ckpt],
            settings,
            lambda: score_proposals(hpool, strategy_proposals(model, hpool, strategy, n, num_steps=cfg.num_steps)),
        )

    jobs = [
        ("sft-uncond (ordinary SFT)", uncond, uncond_ckpt, "unconditional"),
        *[(f"intent/{s}", policy, ckpt, s) for s in SINGLE],
    ]
    for label, model, model_ckpt, strategy in tqdm(jobs, desc="best-of-K proposals", unit="strategy"):
        scores = scores_of(model, model_ckpt, strategy)
        per_scene[label] = {k: expected_best_of_k(scores, k) for k in ks}
    pooled_scores = scores_of(policy, ckpt, "pooled")
    pooled_scores = pooled_scores.reshape(-1, NUM_INTENTS, n // NUM_INTENTS)
    per_scene["intent/pooled (8 x n)"] = {
        k: expected_best_pooled(pooled_scores, k // NUM_INTENTS) if k >= NUM_INTENTS and k % NUM_INTENTS == 0 else None
        for k in ks
    }
    curves = {lbl: list(c.values()) for lbl, c in curve_means(per_scene).items()}
    stderr = {
        lbl: [paired_margin(v, 0.0)[1] if v is not None else float("nan") for v in c.values()]  # level's SE
        for lbl, c in per_scene.items()
    }
    margins = {
        lbl: {k: paired_margin(v, logged_scenes) for k, v in c.items() if v is not None} for lbl, c in per_scene.items()
    }
    logged = float(logged_scenes.mean())
    plot_best_of_k(curves, ks, logged, out / "best_of_k.png")
    plot_best_of_k(
        {lbl: [mk[k][0] if k in mk else float("nan") for k in ks] for lbl, mk in margins.items()},
        ks,
        0.0,
        out / "best_of_k_margin.png",
        "Best-of-K minus the logged trajectory, scene by scene",
        stderr={lbl: [mk[k][1] if k in mk else float("nan") for k in ks] for lbl, mk in margins.items()},
        ylabel="mean over scenes of E[best-of-K] − logged RFS",
        reference="logged trajectory",
    )
    (out / "best_of_k.json").write_text(
        json.dumps(
            {
                "K": ks,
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
        for label, ys in curves.items():
            f.write(f"{label}," + ",".join(f"{y:.4f}" for y in ys) + "\n")
    return per_scene


def curve_means(per_scene: dict[str, dict[int, torch.Tensor | None]]) -> dict[str, dict[int, float]]:
    """Mean over scenes of each curve's per-scene values (NaN where a curve has no point at that K)."""
    return {
        lbl: {k: float(v.mean()) if v is not None else float("nan") for k, v in c.items()}
        for lbl, c in per_scene.items()
    }


def seed_mean_curve(rows_list: list[list[dict]], metric: str) -> tuple[list[int], list[float]]:
    """``metric`` against iteration, averaged over seeds at the iterations every seed evaluated."""
    per_seed = [{r["step"]: r[metric] for r in _held(rows)} for rows in rows_list]
    steps = sorted(set.intersection(*[set(p) for p in per_seed]))
    return steps, [sum(p[t] for p in per_seed) / len(per_seed) for t in steps]


def training_seconds(rows: list[dict]) -> float:
    """Logged wall time of a run; ``time_s`` restarts at 0 in each resumed process, so segments are summed."""
    total, last = 0.0, 0.0
    for r in rows:
        t = r.get("time_s", last)
        if t < last:
            total += last
        last = t
    return total + last


def _held(rows: list[dict]) -> list[dict]:
    return [r for r in rows if "eval/rfs/held_out" in r]


def reward_ablation_section(runs: dict, out: Path) -> list[str]:
    """DIAL Table 4 (reward variants) and Figure 4 (samples per intent), each against the seed-0 main run."""
    lines = []
    main = runs.get("multi", [None])[0]
    rewards = [n for n in runs if n.startswith("reward-")]
    if rewards and main is not None:
        base = peak(main)["peak"]["eval/rfs/held_out"]
        rows = []
        for name, rr in [("main (multi, seed 0)", main), *[(n, runs[n][0]) for n in rewards]]:
            agg, tau, anchors = REWARD_VARIANTS["main" if name.startswith("main") else name[len("reward-") :]]
            pk = peak(rr)["peak"]
            rows.append(
                [
                    name,
                    agg,
                    f"{tau:g}" if agg == "softmax" else "--",
                    "dense" if len(anchors) > 2 else "standard (3, 5) s",
                    f"{pk['eval/rfs/held_out']:.3f}",
                    f"{pk['eval/rfs/held_out'] - base:+.3f}",
                    f"{pk['eval/tr/held_out']:.1f}%",
                    f"{pk['eval/rfs/full']:.3f}",
                    f"{_held(rr)[-1]['eval/rfs/held_out']:.3f}",
                ]
            )
        lines += [
            "## Reward ablation (DIAL Table 4)",
            "",
            "Multi-intent GRPO, seed 0, only the training reward changed; every evaluation uses the standard "
            "RFS. Δ is against the main run with the same seed. One seed per row: read differences smaller "
            "than the seed spread of Table 2 as noise.",
            "",
            markdown_table(
                [
                    "reward",
                    "rater aggregation",
                    "τ",
                    "trust-region anchors",
                    "held peak",
                    "Δ main",
                    "TR",
                    "full RFS",
                    "held at end",
                ],
                rows,
            ),
            "",
        ]
    sweep = sorted((int(n[1:]), n) for n in runs if n.startswith("S") and n[1:].isdigit())
    if sweep and main is not None:
        pts = sorted([(2, "multi", main), *[(s, n, runs[n][0]) for s, n in sweep]])
        rows = [
            [
                s,
                8,
                8 * s,
                f"{peak(rr)['peak']['eval/rfs/held_out']:.3f}",
                f"{_held(rr)[-1]['eval/rfs/held_out']:.3f}",
                f"{peak(rr)['peak']['eval/tr/held_out']:.1f}%",
                f"{training_seconds(rr):.0f}",
            ]
            for s, n, rr in pts
        ]
        plot_curves(
            {
                "held-out peak": ([p[0] for p in pts], [peak(p[2])["peak"]["eval/rfs/held_out"] for p in pts]),
                "held-out at end": ([p[0] for p in pts], [_held(p[2])[-1]["eval/rfs/held_out"] for p in pts]),
            },
            out / "samples_per_intent.png",
            "held-out RFS",
            "Samples per intent (C = 8, K = 8·S)",
            xlabel="S (samples per intent)",
        )
        lines += [
            "## Samples per intent (DIAL Figure 4)",
            "",
            "Multi-intent GRPO with C = 8 intents and S samples each (K = 8·S trajectories per scene), seed 0; "
            "S = 2 is the main run. The group grows with S, so so does the cost of an iteration.",
            "",
            "![samples per intent](samples_per_intent.png)",
            "",
            markdown_table(["S", "C", "K", "held peak", "held at end", "TR at peak", "training s"], rows),
            "",
        ]
    return lines


def findings_section(
    runs: dict,
    cfg,
    bok: dict,
    ks: list[int],
    logged: float,  # noqa: ANN001
    per_scene: dict | None = None,
) -> list[str]:
    """The paper's four claims, each checked against this run's numbers (a finding, not a target).

    Best-of-K claims compare per-scene expected best-of-K values on the same held-out scenes (``per_scene``:
    label → K → [F], plus ``"logged"`` → [F]); a margin counts beyond two standard errors over scenes, so a
    crossing within the scene-sampling noise is reported as not resolved rather than as a crossing.
    """
    out = []
    if bok and per_scene:
        ref = per_scene["logged"]
        sft_label = "sft-uncond (ordinary SFT)"
        kmax = ks[-1]

        def vs_logged(label: str, k: int) -> tuple[float, float] | None:
            v = per_scene.get(label, {}).get(k)
            return None if v is None else paired_margin(v, ref)

        def clear_cross(label: str) -> int | None:  # first K clearly above the logged line
            return next((k for k in ks if (m := vs_logged(label, k)) and m[0] > 2 * m[1]), None)

        if sft_label in bok:
            m, se = vs_logged(sft_label, kmax)
            verdict = (
                "**holds**"
                if m < -2 * se
                else f"**does not hold here** (clearly above from K = {clear_cross(sft_label)})"
                if m > 2 * se
                else "**not resolved** (within two standard errors)"
            )
            out.append(
                f"- *SFT best-of-K saturates below the logged trajectory*: ordinary SFT reaches "
                f"{bok[sft_label][kmax]:.3f} at K = {kmax} against the logged {logged:.3f} (margin {m:+.3f} "
                f"± {se:.3f} over scenes) — {verdict}."
            )
        nominal = {lbl: next((k for k in ks if v[k] >= logged), None) for lbl, v in bok.items()}
        clear = {lbl: clear_cross(lbl) for lbl in bok}
        sft_k = clear.get(sft_label)
        earlier = [
            lbl.split("/", 1)[-1]
            for lbl, k in clear.items()
            if lbl.startswith("intent/") and k is not None and (sft_k is None or k < sft_k)
        ]
        verdict = (
            f"**holds** for {', '.join(earlier)} (clearly above the logged line at a smaller K than ordinary SFT)"
            if earlier
            else "**does not hold here**: no intent strategy is clearly above the logged line earlier than ordinary SFT"
        )
        out.append(
            f"- *Intent-CFG sampling crosses the logged line at small K*: {verdict}. First K clearly above "
            "(margin beyond two standard errors) / at or above: "
            + ", ".join(f"{lbl.split('/', 1)[-1]} {clear[lbl] or 'never'} / {nominal[lbl] or 'never'}" for lbl in bok)
            + "."
        )
        pooled = per_scene.get("intent/pooled (8 x n)", {}).get(kmax)
        if pooled is not None and sft_label in per_scene:
            m, se = paired_margin(pooled, per_scene[sft_label][kmax])
            best_single = max(
                (v[kmax], lbl) for lbl, v in bok.items() if lbl.startswith("intent/") and "pooled" not in lbl
            )
            verdict = "**holds**" if m > 2 * se else "**does not hold here**" if m < -2 * se else "**not resolved**"
            out.append(
                f"- *Pooling over the eight intents lifts the ceiling*: pooled {float(pooled.mean()):.3f} vs "
                f"ordinary SFT {bok[sft_label][kmax]:.3f} at K = {kmax} (margin {m:+.3f} ± {se:.3f} over "
                f"scenes) — {verdict} against SFT; the best single strategy "
                f"({best_single[1].split('/', 1)[-1]}) reaches {best_single[0]:.3f}."
            )
    if "multi" in runs:
        m = [peak(r)["peak"]["eval/rfs/held_out"] for r in runs["multi"]]
        others = {
            name: [peak(r)["peak"]["eval/rfs/held_out"] for r in runs[name]]
            for name in cfg.strategies
            if name != "multi" and name in runs
        }
        end = {
            name: mean_spread([_held(r)[-1]["eval/rfs/held_out"] for r in runs[name]])
            for name in cfg.strategies
            if name in runs
        }
        if others:
            out.append(
                multi_intent_claim(m, others)
                + " At the last iteration: "
                + ", ".join(f"{k} {v}" for k, v in end.items())
                + "."
            )
    return ["## The paper's claims, as measured here", "", *out, ""] if out else []


def training_machines(run_dirs: list[Path]) -> dict[str, int]:
    """How many run segments (starts and resumes) ran on each machine, from the runs' ``machines.jsonl``."""
    counts: dict[str, int] = {}
    for d in run_dirs:
        lines = (d / MACHINES).read_text().splitlines() if (d / MACHINES).exists() else []
        for m in [describe_machine(json.loads(line)) for line in lines] or ["a machine it did not record"]:
            counts[m] = counts.get(m, 0) + 1
    return counts


def seed_margin(a: list[float], b: list[float]) -> tuple[float, float]:
    """Difference of seed means ``mean(a) - mean(b)`` and its standard error ``sqrt(s_a²/n_a + s_b²/n_b)``
    (sample variances; NaN with fewer than two seeds on either side)."""

    def mean_var(v: list[float]) -> tuple[float, float]:
        mu = sum(v) / len(v)
        return mu, (sum((x - mu) ** 2 for x in v) / (len(v) - 1) if len(v) > 1 else float("nan"))

    (ma, va), (mb, vb) = mean_var(a), mean_var(b)
    return ma - mb, (va / len(a) + vb / len(b)) ** 0.5


def multi_intent_claim(multi: list[float], others: dict[str, list[float]]) -> str:
    """DIAL's Table 2 claim checked with the seed noise: a margin counts only beyond two standard errors.

    With one seed there is no spread to compare against, so the verdict is nominal and says so.
    """
    n = min(len(multi), *(len(v) for v in others.values()))
    head = (
        f"- *Multi-intent GRPO beats every single-intent recipe* (held-out peak, {len(multi)} seed"
        f"{'s' if len(multi) > 1 else ''}): multi {mean_spread(multi)} — "
    )
    margins = {name: seed_margin(multi, v) for name, v in others.items()}
    if n < 2:
        closest = min(margins, key=lambda k: margins[k][0])
        d = margins[closest][0]
        return head + (
            f"**{'nominally holds' if d > 0 else 'nominally does not hold'}** (closest: {closest}, "
            f"margin {d:+.3f}); one seed has no spread to judge a margin by, so this is not a finding "
            "(the `full` preset runs three)."
        )
    beaten = [f"{k} {mean_spread(others[k])} ({d:+.3f} ± {se:.3f})" for k, (d, se) in margins.items() if d < -2 * se]
    tied = [f"{k} {mean_spread(others[k])} ({d:+.3f} ± {se:.3f})" for k, (d, se) in margins.items() if abs(d) <= 2 * se]
    wins = [f"{k} ({d:+.3f} ± {se:.3f})" for k, (d, se) in margins.items() if d > 2 * se]
    parts = []
    if beaten:
        parts.append("; ".join(beaten) + " beat it")
    if tied:
        parts.append("; ".join(tied) + " within the noise")
    if wins:
        parts.append("it beats " + ", ".join(wins))
    verdict = "does not hold here" if beaten else ("not shown here" if tied else "holds")
    return (
        head
        + f"**{verdict}**: "
        + "; ".join(parts)
        + " (margin ± its standard error over seeds; a margin counts beyond two standard errors)."
    )


def code_version() -> str:
    """The git commit of the code that wrote the report (``+dirty`` with uncommitted changes outside reports/)."""
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True)
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no", "--", ".", ":!reports"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()  # reports are outputs
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return head.stdout.strip() + ("+dirty" if dirty else "")


def write_report(
    out,
    cfg,
    invocation,
    runs,
    diversity,
    bok,
    ks,
    logged,
    commands,
    timings,  # noqa: ANN001
    sft_rows,
    eval_seconds,
    machines,
    per_scene,
) -> None:  # noqa: ANN001
    lines = [f"# DIAL on the embedded benchmark — report `{cfg.name}`", ""]
    lines += [
        f"Generated {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())} by `{invocation}` at commit "
        f"`{code_version()}`. Held-out = the 100-sequence hash split (split_seed 43) of the RFS pool. "
        f"Seeds: {list(cfg.seeds)}. GRPO iterations and model sizes are reduced for 2 CPU cores: these "
        "numbers test the mechanisms, not the paper's absolute values.",
        "",
        f"Written on {describe_machine(machine_info())}; the trainings ran on "
        + "; ".join(f"{m} ({n} run segment{'s' if n > 1 else ''})" for m, n in machines.items())
        + ". Runs are bit-exact on one machine, not across CPU instruction sets.",
        "",
    ]
    srows = []
    for kind, rows in sft_rows.items():
        ev = [r for r in rows if "eval/rfs/held_out" in r][-1]
        srows.append(
            [
                f"SFT {kind}",
                f"{ev['eval/rfs/held_out']:.3f}",
                f"{ev['eval/rfs/full']:.3f}",
                f"{ev['eval/tr/held_out']:.1f}%",
                f"{ev['eval/intent/accuracy']:.3f}",
                f"{ev['eval/rfs/best_of_8_held_out']:.3f}",
            ]
        )
    lines += [
        "## Stage 1 (deployment decode: classifier intent → ODE with CFG; the baseline decodes with NULL)",
        "",
        markdown_table(["model", "held RFS", "full RFS", "TR (held)", "intent acc.", "best-of-8 (held)"], srows),
        "",
        "![sft loss](sft_loss.png)",
        "",
    ]
    main_rows = []
    for name in ("multi",):
        if name in runs:
            pk = [peak(r) for r in runs[name]]
            main_rows.append(
                [
                    "SFT init",
                    mean_spread([p["init"]["eval/rfs/held_out"] for p in pk]),
                    "--",
                    mean_spread([p["init"]["eval/tr/held_out"] for p in pk], 1) + "%",
                    mean_spread([p["init"]["eval/rfs/full"] for p in pk]),
                ]
            )
            main_rows.append(
                [
                    "DIAL multi-intent, RL peak",
                    mean_spread([p["peak"]["eval/rfs/held_out"] for p in pk]),
                    mean_spread([p["peak"]["eval/rfs/held_out"] - p["init"]["eval/rfs/held_out"] for p in pk]),
                    mean_spread([p["peak"]["eval/tr/held_out"] for p in pk], 1) + "%",
                    mean_spread([p["peak"]["eval/rfs/full"] for p in pk]),
                ]
            )
    lines += [
        "## Main result (DIAL Table 1 protocol)",
        "",
        markdown_table(["stage", "held RFS", "Δ RL", "TR (held)", "full RFS"], main_rows),
        "",
    ]
    rows = []
    for name in cfg.strategies:
        if name not in runs:
            continue
        pk = [peak(r) for r in runs[name]]
        c, s = (8, 2) if name == "multi" else (1, 16)
        rows.append(
            [
                name,
                c,
                s,
                c * s,
                mean_spread([p["peak"]["eval/rfs/held_out"] for p in pk]),
                "/".join(str(p["peak"]["step"]) for p in pk),
                mean_spread([p["peak"]["eval/tr/held_out"] for p in pk], 1) + "%",
                mean_spread([p["peak"]["eval/rfs/full"] for p in pk]),
                mean_spread(
                    [[r for r in rr if "eval/rfs/held_out" in r][-1]["eval/rfs/held_out"] for rr in runs[name]]
                ),
            ]
        )
    lines += [
        "## Multi- vs single-intent (DIAL Table 2)",
        "",
        "Mean ± std over seeds. *held peak* is the best of the run's held-out evaluations (the checkpoint "
        "selection rule), so it is optimistic by selection; *held at end* is the last iteration's.",
        "",
        markdown_table(
            ["group composition", "C", "S", "K", "held peak", "peak iter", "TR", "full RFS", "held at end"], rows
        ),
        "",
    ]
    lines += reward_ablation_section(runs, out)
    lines += findings_section(runs, cfg, bok, ks, logged, per_scene)
    if bok:
        lines += [
            "## Proposal ceiling: expected best-of-K standard RFS (DIAL Figure 3)",
            "",
            f"Unbiased order-statistic estimates from N = {cfg.best_of_k_samples} ODE samples per held-out scene "
            f"(fresh noise each); the pooled curve draws K/8 per intent. Logged trajectory: {logged:.3f}. The second "
            "plot is each curve's margin over the logged trajectory on the same scenes, with ±2 standard errors "
            "over scenes (also in `best_of_k.json`): where a band still covers 0 the crossing is not resolved.",
            "",
            "![best-of-K](best_of_k.png)",
            "",
            "![best-of-K margin](best_of_k_margin.png)",
            "",
            markdown_table(
                ["curve", *[f"K={k}" for k in ks]],
                [[lbl, *[f"{v:.3f}" if v == v else "" for v in vals.values()]] for lbl, vals in bok.items()],
            ),
            "",
        ]
    drows = []
    for name, d in diversity.items():
        drows.append(
            [
                name,
                *[
                    mean_spread(d[k] if isinstance(d[k], list) else [d[k]])
                    for k in ("D1", "D2", "D3@1", "D3@16", "gap")
                ],
            ]
        )
    lines += [
        "## Diversity at a common iteration (DIAL Table 3)",
        "",
        "Every RL variant at its last iteration; D1 in metres; CFG off.",
        "",
        markdown_table(["sampling", "D1 (m)", "D2", "D3@1", "D3@16", "gap"], drows),
        "",
    ]
    lines += [
        "## Training curves (DIAL Figure 5)",
        "",
        "![curves](training_curves.png)",
        "",
        "![train vs held](train_vs_held.png)",
        "",
        "## Gallery",
        "",
        "Eight intent-conditioned trajectories (coloured, each with its standard RFS), raters and the logged "
        "future on held-out frames: SFT init, then the multi-intent RL peak.",
        "",
        "![gallery sft](gallery_sft.png)",
        "",
        "![gallery multi](gallery_multi_peak.png)",
        "",
    ]
    recorded = {f"sft-{k}": training_seconds(rows) for k, rows in sft_rows.items()}
    for name, rows_list in runs.items():
        seeds = cfg.seeds if name in cfg.strategies else (0,)
        recorded.update(
            {f"grpo-{name}-s{seed}": training_seconds(rows) for seed, rows in zip(seeds, rows_list, strict=True)}
        )
    recorded.update({k: v for k, v in eval_seconds.items() if v > 0})  # 0: cached before times were recorded
    lines += [
        "## Commands",
        "",
        "```",
        *commands,
        "```",
        "",
        "## Wall time (s, this machine)",
        "",
        "`this invocation`: what the driver spent on the job now (`reused`: it had finished before; "
        "`cached`: every evaluation was read from the cache); `own time`: a training run's logged time, "
        "summed over resumed segments, or what an evaluation took when it ran (kept with the cache).",
        "",
        markdown_table(
            ["job", "this invocation", "own time"],
            [
                [
                    k,
                    v if isinstance(v, str) else f"{v:.0f}" if v else "reused",
                    f"{recorded[k]:.0f}" if k in recorded else "--",
                ]
                for k, v in timings.items()
            ],
        ),
        "",
    ]
    (out / "report.md").write_text("\n".join(lines))


if __name__ == "__main__":
    main()
