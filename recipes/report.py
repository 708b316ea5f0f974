"""Run the trainings the paper's claims need, one after another, and write reports/<name>/report.md.

    python recipes/report.py --preset quick    # the README main job: 1 seed, multi vs 4 single-intent recipes
    python recipes/report.py --preset full     # 3 seeds, + reward ablation (Table 4) and S sweep (Figure 4)
    python recipes/report.py --preset smoke    # seconds, on the smoke benchmark (tests)

Every training is a separate `recipes/sft.py` / `recipes/grpo_multi_intent.py` process; a finished run is reused
and an interrupted one resumed, so rerunning the driver continues where it stopped. Then the evaluation (best-of-K
ceilings, diversity, training curves, gallery) runs in this process and the report is written with its figures.
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import time
from pathlib import Path

import torch

from dial_trl import keys
from dial_trl.checkpoint import load_checkpoint
from dial_trl.config import option, parse_config
from dial_trl.data import load_benchmark
from dial_trl.evaluation.best_of_k import best_of_k_curve, expected_best_pooled
from dial_trl.evaluation.diversity import diversity_metrics, score_proposals, strategy_proposals
from dial_trl.evaluation.plots import markdown_table, mean_spread, plot_best_of_k, plot_curves, plot_gallery
from dial_trl.intents import NUM_INTENTS
from dial_trl.rewards.rfs import rater_feedback_score
from dial_trl.training import CHECKPOINT_DIR, LAST, policy_from_checkpoint, pool_held_out, read_metrics

SINGLE = ("gt", "predicted", "top_rater", "random")


@dataclasses.dataclass
class ReportConfig:
    name: str = option("quick", "report name: reports/<name>/report.md")
    sft_args: tuple[str, ...] = option((), "extra arguments for both SFT runs")
    grpo_args: tuple[str, ...] = option((), "extra arguments for every GRPO run")
    sft_preset: str = option("default", "recipes/sft.py preset of the intent model ('baseline' variant is derived)")
    runs_root: str = option("runs", "where trainings write their run directories")
    run_prefix: str = option("auto", "run-directory prefix; 'auto': none for 'quick' (the README's runs), else "
                                     "'<name>-'")
    seeds: tuple[int, ...] = option((0,), "GRPO seeds for the multi- vs single-intent comparison")
    strategies: tuple[str, ...] = option(("multi", *SINGLE), "GRPO strategies to compare")
    reward_variants: tuple[str, ...] = option((), "DIAL Table 4 rows to train (multi, seed 0); main is 'multi'")
    samples_per_intent: tuple[int, ...] = option((), "S sweep at C = 8 (DIAL Figure 4); S = 2 is the main run")
    best_of_k_samples: int = option(64, "N samples per held-out scene for the best-of-K curves (K <= N)")
    gallery_frames: int = option(4, "held-out frames in the gallery")
    num_steps: int = option(10, "ODE steps of every evaluation decode")


PRESETS = {
    "default": {},  # = quick
    "quick": {},
    "full": {"name": "full", "seeds": (0, 1, 2), "reward_variants": ("A", "B", "C", "D", "tau0.5", "mean"),
             "samples_per_intent": (1, 3, 4), "best_of_k_samples": 128},
    "smoke": {"name": "smoke", "sft_preset": "smoke", "runs_root": "runs/report-smoke", "best_of_k_samples": 16,
              "grpo_args": ("--iterations", "2", "--eval-every", "1", "--scenes-per-batch", "2", "--num-steps",
                            "2"), "gallery_frames": 2, "num_steps": 2, "strategies": ("multi", "random")},
}


def run_recipe(script: str, run_dir: Path, args: list[str], done: callable) -> float:
    """Run a recipe into ``run_dir`` unless it already finished; resume it if it was interrupted."""
    last = run_dir / CHECKPOINT_DIR / LAST
    if last.exists() and done(load_checkpoint(last)):
        print(f"[report] reusing finished run {run_dir}")
        return 0.0
    cmd = [sys.executable, f"recipes/{script}", *args, "--run-dir", str(run_dir)] + (["--resume"] if last.exists()
                                                                                     else [])
    print("[report] $ " + " ".join(cmd[1:]), flush=True)
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True)
    return time.perf_counter() - t0


def peak(rows: list[dict]) -> dict:
    evals = [r for r in rows if "eval/rfs/held_out" in r]
    best = max(evals, key=lambda r: r["eval/rfs/held_out"])
    return {"init": evals[0], "peak": best}


def main(argv: list[str] | None = None) -> Path:
    cfg: ReportConfig = parse_config(ReportConfig, PRESETS, argv, __doc__)
    out = Path("reports") / cfg.name
    out.mkdir(parents=True, exist_ok=True)
    root = Path(cfg.runs_root)
    commands, timings = [], {}

    # 1. SFT: intent-conditioned and ordinary (no intents).
    prefix = cfg.run_prefix if cfg.run_prefix != "auto" else ("" if cfg.name == "quick" else f"{cfg.name}-")
    sft_dirs = {"intent": root / "sft" / f"{prefix}default", "uncond": root / "sft" / f"{prefix}default-uncond"}
    for kind, d in sft_dirs.items():
        args = ["--preset", cfg.sft_preset, *(["--unconditional"] if kind == "uncond" else []), *cfg.sft_args]
        want = parse_sft_steps(args)
        timings[f"sft-{kind}"] = run_recipe("sft.py", d, args, lambda p, w=want: p["step"] >= w)
        commands.append(f"python recipes/sft.py {' '.join(args)} --run-dir {d}")
    sft_ckpt = sft_dirs["intent"] / CHECKPOINT_DIR / LAST

    # 2. GRPO variants.
    variants: dict[str, list[Path]] = {}
    jobs: list[tuple[str, int, list[str]]] = []
    for strategy in cfg.strategies:
        for seed in cfg.seeds:
            jobs.append((strategy, seed, ["--strategy", strategy, "--seed", str(seed)]))
    for rv in cfg.reward_variants:
        jobs.append((f"reward-{rv}", 0, ["--reward-variant", rv]))
    for s in cfg.samples_per_intent:
        jobs.append((f"S{s}", 0, ["--samples-per-intent", str(s)]))
    for name, seed, extra in jobs:
        d = root / "grpo" / f"{prefix}{name}-s{seed}"
        args = ["--sft-checkpoint", str(sft_ckpt), *extra, *cfg.grpo_args, "--no-wandb"]
        iters = parse_grpo_iterations(args)
        timings[f"grpo-{name}-s{seed}"] = run_recipe("grpo_multi_intent.py", d, args,
                                                     lambda p, w=iters: p["iteration"] >= w)
        commands.append(f"python recipes/grpo_multi_intent.py {' '.join(args)} --run-dir {d}")
        variants.setdefault(name, []).append(d)

    # 3. Evaluation on the held-out split.
    policy, sft_payload = policy_from_checkpoint(sft_ckpt)
    uncond, _ = policy_from_checkpoint(sft_dirs["uncond"] / CHECKPOINT_DIR / LAST)
    bench = load_benchmark(sft_payload["config"]["dataset"], tuple(policy.image_keys))
    pool, held = bench.pool.frames, pool_held_out(bench)
    hpool = pool[held]
    logged = rater_feedback_score(hpool[keys.ACTION], hpool[keys.RATER_TRAJECTORIES], hpool[keys.RATER_SCORES],
                                  hpool[keys.INIT_SPEED].reshape(-1)).score.double().mean().item()
    n = cfg.best_of_k_samples
    ks = [k for k in (1, 2, 4, 8, 16, 32, 64, 128) if k <= n]
    curves, bok = {}, {}
    t0 = time.perf_counter()
    if n:
        curves, bok = best_of_k_section(cfg, policy, uncond, hpool, ks, logged, out)
    timings["eval-best-of-k"] = time.perf_counter() - t0
    diversity = {"SFT init (no RL)": diversity_metrics(policy, hpool, cfg.num_steps)}
    for name, dirs in variants.items():
        ds = [diversity_metrics(policy_from_checkpoint(d / CHECKPOINT_DIR / LAST)[0], hpool, cfg.num_steps)
              for d in dirs]
        diversity[name] = {k: [x[k] for x in ds] for k in ds[0]}

    sft_rows = {k: read_metrics(d) for k, d in sft_dirs.items()}
    plot_curves({f"SFT {k}": ([r["step"] for r in rows if "losses/flow" in r],
                              [r["losses/flow"] for r in rows if "losses/flow" in r]) for k, rows in sft_rows.items()},
                out / "sft_loss.png", "flow-matching loss", "Stage-1 training loss", xlabel="SFT step", logy=True)
    runs = {name: [read_metrics(d) for d in dirs] for name, dirs in variants.items()}
    curves_held, curves_split = {}, {}
    for name, rows_list in runs.items():
        rows = rows_list[0]
        ev = [r for r in rows if "eval/rfs/held_out" in r]
        curves_held[name] = ([r["step"] for r in ev], [r["eval/rfs/held_out"] for r in ev])
        if name in cfg.strategies:
            curves_split[f"{name} held-out"] = curves_held[name]
            curves_split[f"{name} RL-train"] = ([r["step"] for r in ev], [r["eval/rfs/rl_train"] for r in ev])
    plot_curves({k: v for k, v in curves_held.items() if k in cfg.strategies}, out / "training_curves.png",
                "held-out RFS", "Held-out RFS during GRPO (seed 0)")
    plot_curves(curves_split, out / "train_vs_held.png", "RFS", "RL-train split vs held-out (reward hacking)")
    frames = torch.nonzero(held).reshape(-1)[:cfg.gallery_frames].tolist()
    plot_gallery(policy, pool, frames, out / "gallery_sft.png", num_steps=cfg.num_steps)
    if "multi" in variants:
        best_multi = variants["multi"][0] / CHECKPOINT_DIR / "best.pt"
        plot_gallery(policy_from_checkpoint(best_multi)[0], pool, frames, out / "gallery_multi_peak.png",
                     num_steps=cfg.num_steps)
    write_report(out, cfg, runs, diversity, bok, ks, logged, commands, timings, sft_rows)
    print(f"[report] wrote {(out / 'report.md').resolve()}")
    return out / "report.md"


def best_of_k_section(cfg, policy, uncond, hpool, ks, logged, out):  # noqa: ANN001, ANN201
    """Figure 3: curves for ordinary SFT, the four per-sample strategies and 8-intent pooling (+ CSV/JSON/PNG)."""
    n = cfg.best_of_k_samples
    curves, bok = {}, {}
    for label, model, strategy in [("sft-uncond (ordinary SFT)", uncond, "unconditional"),
                                   *[(f"intent/{s}", policy, s) for s in SINGLE]]:
        scores = score_proposals(hpool, strategy_proposals(model, hpool, strategy, n, num_steps=cfg.num_steps))
        curves[label] = best_of_k_curve(scores, ks)
    pooled_scores = score_proposals(hpool, strategy_proposals(policy, hpool, "pooled", n, num_steps=cfg.num_steps))
    pooled_scores = pooled_scores.reshape(-1, NUM_INTENTS, n // NUM_INTENTS)
    pk = [k for k in ks if k >= NUM_INTENTS and k % NUM_INTENTS == 0]
    curves["intent/pooled (8 x n)"] = [float("nan")] * (len(ks) - len(pk)) + [
        float(expected_best_pooled(pooled_scores, k // NUM_INTENTS).mean()) for k in pk]
    for label, ys in curves.items():
        bok[label] = dict(zip(ks, ys, strict=True))
    plot_best_of_k(curves, ks, logged, out / "best_of_k.png")
    (out / "best_of_k.json").write_text(json.dumps({"K": ks, "logged_rfs": logged, "curves": bok}, indent=1))
    with (out / "best_of_k.csv").open("w") as f:
        f.write("curve," + ",".join(f"K={k}" for k in ks) + "\n")
        for label, ys in curves.items():
            f.write(f"{label}," + ",".join(f"{y:.4f}" for y in ys) + "\n")
    return curves, bok


def _recipe_config(script: str, args: list[str]):  # noqa: ANN202
    """The resolved config another recipe would run with these arguments (to tell a finished run)."""
    import importlib.util

    path = Path(__file__).with_name(script)
    spec = importlib.util.spec_from_file_location(f"_recipe_{path.stem}", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    cls = mod.SFTConfig if script == "sft.py" else mod.GRPOConfig
    return parse_config(cls, mod.PRESETS, [a for a in args if a != "--resume"])


def parse_sft_steps(args: list[str]) -> int:
    return _recipe_config("sft.py", args).steps


def parse_grpo_iterations(args: list[str]) -> int:
    return _recipe_config("grpo_multi_intent.py", args).iterations


def write_report(out, cfg, runs, diversity, bok, ks, logged, commands, timings, sft_rows) -> None:  # noqa: ANN001
    lines = [f"# DIAL on the embedded benchmark — report `{cfg.name}`", ""]
    lines += [f"Generated {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())} by `python recipes/report.py "
              f"--preset {cfg.preset}`. Held-out = the 100-sequence hash split (split_seed 43) of the RFS pool. "
              f"Seeds: {list(cfg.seeds)}. GRPO iterations and model sizes are reduced for 2 CPU cores: these "
              "numbers test the mechanisms, not the paper's absolute values.", ""]
    srows = []
    for kind, rows in sft_rows.items():
        ev = [r for r in rows if "eval/rfs/held_out" in r][-1]
        srows.append([f"SFT {kind}", f"{ev['eval/rfs/held_out']:.3f}", f"{ev['eval/rfs/full']:.3f}",
                      f"{ev['eval/tr/held_out']:.1f}%", f"{ev['eval/intent/accuracy']:.3f}",
                      f"{ev['eval/rfs/best_of_8_held_out']:.3f}"])
    lines += ["## Stage 1 (deployment decode: classifier intent → ODE with CFG; the baseline decodes with NULL)", "",
              markdown_table(["model", "held RFS", "full RFS", "TR (held)", "intent acc.", "best-of-8 (held)"],
                             srows), "", "![sft loss](sft_loss.png)", ""]
    main_rows = []
    for name in ("multi",):
        if name in runs:
            pk = [peak(r) for r in runs[name]]
            main_rows.append(["SFT init", mean_spread([p["init"]["eval/rfs/held_out"] for p in pk]), "--",
                              mean_spread([p["init"]["eval/tr/held_out"] for p in pk], 1) + "%",
                              mean_spread([p["init"]["eval/rfs/full"] for p in pk])])
            main_rows.append(["DIAL multi-intent, RL peak", mean_spread([p["peak"]["eval/rfs/held_out"] for p in pk]),
                              mean_spread([p["peak"]["eval/rfs/held_out"] - p["init"]["eval/rfs/held_out"]
                                           for p in pk]),
                              mean_spread([p["peak"]["eval/tr/held_out"] for p in pk], 1) + "%",
                              mean_spread([p["peak"]["eval/rfs/full"] for p in pk])])
    lines += ["## Main result (DIAL Table 1 protocol)", "",
              markdown_table(["stage", "held RFS", "Δ RL", "TR (held)", "full RFS"], main_rows), ""]
    rows = []
    for name in cfg.strategies:
        if name not in runs:
            continue
        pk = [peak(r) for r in runs[name]]
        c, s = (8, 2) if name == "multi" else (1, 16)
        rows.append([name, c, s, c * s, mean_spread([p["peak"]["eval/rfs/held_out"] for p in pk]),
                     "/".join(str(p["peak"]["step"]) for p in pk), mean_spread([p["peak"]["eval/tr/held_out"]
                                                                                for p in pk], 1) + "%",
                     mean_spread([p["peak"]["eval/rfs/full"] for p in pk]),
                     mean_spread([[r for r in rr if "eval/rfs/held_out" in r][-1]["eval/rfs/held_out"]
                                  for rr in runs[name]])])
    lines += ["## Multi- vs single-intent (DIAL Table 2)", "",
              markdown_table(["group composition", "C", "S", "K", "held peak", "peak iter", "TR", "full RFS",
                              "held at end"], rows), ""]
    extra = [n for n in runs if n.startswith("reward-") or n.startswith("S")]
    if extra:
        rrows = [[n, mean_spread([peak(r)["peak"]["eval/rfs/held_out"] for r in runs[n]]),
                  mean_spread([peak(r)["peak"]["eval/tr/held_out"] for r in runs[n]], 1) + "%",
                  mean_spread([peak(r)["peak"]["eval/rfs/full"] for r in runs[n]])] for n in extra]
        lines += ["## Reward ablation (DIAL Table 4) and samples per intent (DIAL Figure 4)", "",
                  "`multi` is the main configuration (softmax τ = 0.3, dense anchors, S = 2).", "",
                  markdown_table(["variant", "held peak", "TR", "full peak"], rrows), ""]
    if bok:
        lines += ["## Proposal ceiling: expected best-of-K standard RFS (DIAL Figure 3)", "",
              f"Unbiased order-statistic estimates from N = {cfg.best_of_k_samples} ODE samples per held-out scene "
              f"(fresh noise each); the pooled curve draws K/8 per intent. Logged trajectory: {logged:.3f}.", "",
              "![best-of-K](best_of_k.png)", "",
              markdown_table(["curve", *[f"K={k}" for k in ks]],
                             [[lbl, *[f"{v:.3f}" if v == v else "" for v in vals.values()]]
                                  for lbl, vals in bok.items()]), ""]
    drows = []
    for name, d in diversity.items():
        drows.append([name, *[mean_spread(d[k] if isinstance(d[k], list) else [d[k]])
                              for k in ("D1", "D2", "D3@1", "D3@16", "gap")]])
    lines += ["## Diversity at a common iteration (DIAL Table 3)", "",
              "Every RL variant at its last iteration; D1 in metres; CFG off.", "",
              markdown_table(["sampling", "D1 (m)", "D2", "D3@1", "D3@16", "gap"], drows), ""]
    lines += ["## Training curves (DIAL Figure 5)", "", "![curves](training_curves.png)", "",
              "![train vs held](train_vs_held.png)", "", "## Gallery", "",
              "Eight intent-conditioned trajectories (coloured, each with its standard RFS), raters and the logged "
              "future on held-out frames: SFT init, then the multi-intent RL peak.", "",
              "![gallery sft](gallery_sft.png)", "", "![gallery multi](gallery_multi_peak.png)", ""]
    lines += ["## Commands", "", "```", *commands, "```", "", "## Wall time (s, this machine)", "",
              markdown_table(["job", "seconds"], [[k, f"{v:.0f}" if v else "reused"] for k, v in timings.items()]),
              ""]
    (out / "report.md").write_text("\n".join(lines))


if __name__ == "__main__":
    main()
