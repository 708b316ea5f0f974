"""The report (dial_trl.reproduce.report): its claims read against the numbers, its tables by hand, the driver on
the smoke preset."""

import re
import time
from pathlib import Path

import pytest
import torch


def _inputs(runs, per_scene, strategies=("multi", "gt", "random")):
    from dial_trl.reproduce.report import ReportInputs

    return ReportInputs(
        name="t",
        invocation="",
        seeds=(0, 1),
        strategies=strategies,
        best_of_k_samples=16,
        sft_rows={},
        runs=runs,
        layouts={},
        diversity={},
        per_scene=per_scene,
        logged_scenes=torch.full((4,), 8.5, dtype=torch.float64),
        ks=[1, 8, 16],
        commands=[],
        timings={},
        eval_seconds={},
        machines={},
    )


def test_report_claims_are_checked_against_the_numbers():
    from dial_trl.reproduce.report import claims_section

    def run(peak_value):  # a GRPO metrics log: init eval, then one peak
        return [
            {"step": 0, "eval/rfs/held_out": 7.0, "eval/rfs/rl_train": 7.0},
            {"step": 10, "eval/rfs/held_out": peak_value, "eval/rfs/rl_train": peak_value},
        ]

    # Four scenes; the logged trajectory scores 8.5 on each. A curve "c + a" has per-scene values c + a_f, so its
    # margin over the logged line is c - 8.5 with standard error std(a) / 2 (sample std over the 4 scenes).
    a = torch.tensor([0.1, -0.1, 0.1, -0.1], dtype=torch.float64)  # std = 0.1155 -> SE = 0.0577
    b = torch.tensor([0.1, 0.1, -0.1, -0.1], dtype=torch.float64)

    def c(v, noise=a):
        return v + noise

    per_scene = {
        "uncond": {1: c(7.0), 8: c(8.0), 16: c(8.2)},
        "gt": {1: c(7.1), 8: c(8.6), 16: c(8.9)},  # +0.1 at K = 8 is inside 2 SE (0.115)
        "random": {1: c(6.0), 8: c(8.0), 16: c(8.4)},
        "pooled": {1: None, 8: c(8.3), 16: c(9.1, b)},
    }
    runs = {"multi": [run(8.30), run(8.28)], "gt": [run(8.00), run(8.02)], "random": [run(8.31), run(8.25)]}
    text = "\n".join(claims_section(_inputs(runs, per_scene)))
    assert (
        "ordinary SFT reaches 8.200 at K = 16 against the logged 8.500 (margin -0.300 ± 0.058 over scenes) — **holds**"
    ) in text
    # gt is at or above 8.5 from K = 8 but clearly above only at 16; pooling clearly at 16; random, SFT never.
    assert "**holds** for gt, pooled (8 x n) (clearly above the logged line at a smaller K" in text
    assert "sft-uncond (ordinary SFT) never / never, gt 16 / 8, random never / never, pooled (8 x n) 16 / 16." in text
    # pooled - SFT at K = 16: 0.9 + (b - a) = 0.9 + [0, .2, -.2, 0]: std 0.1633, SE 0.0816.
    assert "pooled 9.100 vs ordinary SFT 8.200 at K = 16 (margin +0.900 ± 0.082 over scenes) — **holds**" in text
    near = {**per_scene, "uncond": {1: c(7.0), 8: c(8.0), 16: c(8.55)}}  # +0.05 < 2 SE
    assert "— **not resolved** (within two standard errors)." in claims_section(_inputs({}, near))[2]
    # By hand: multi 8.29 (sample var 2e-4), gt 8.01 (2e-4), random 8.28 (1.8e-3).
    # gt: d = 0.28, SE = sqrt(1e-4 + 1e-4) = 0.0141 -> a win;
    # random: d = 0.01, SE = sqrt(1e-4 + 9e-4) = 0.0316 -> noise.
    assert (
        "multi 8.290 ± 0.010 — **not shown here**: random 8.280 ± 0.030 (+0.010 ± 0.032) within the noise; "
        "it beats gt (+0.280 ± 0.014)"
    ) in text
    runs["random"] = [run(8.10), run(8.12)]  # d = 0.18, SE = 0.0141: a win too
    assert (
        "multi 8.290 ± 0.010 — **holds**: it beats gt (+0.280 ± 0.014), random (+0.180 ± 0.014) (margin"
        in claims_section(_inputs(runs, {}))[-2]
    )
    runs["random"] = [run(8.50), run(8.52)]  # d = -0.22, SE = 0.0141: random wins
    line = claims_section(_inputs(runs, {}))[-2]
    assert "— **does not hold here**: random 8.510 ± 0.010 (-0.220 ± 0.014) beat it; it beats gt" in line
    assert "At the last iteration: multi 8.290 ± 0.010, gt 8.010 ± 0.010, random 8.510 ± 0.010." in line
    one = {"multi": [run(8.222)], "gt": [run(8.0)], "random": [run(8.214)]}  # one seed: no spread, no finding
    assert (
        "multi 8.222 — **nominally holds** (closest: random, margin +0.008); one seed has no spread"
        in claims_section(_inputs(one, {}))[-2]
    )


def test_sft_ablation_table_by_hand():
    import dataclasses

    from dial_trl.reproduce.report import sft_ablation_section

    def log(nl15, logged, held, full, nl2=0.9):  # an SFT metrics log: a training row, then the final evaluation
        return [
            {"step": 10, "losses/flow": 1.0},
            {
                "step": 20,
                "eval/rfs/held_out": held,
                "eval/rfs/full": full,
                "eval/adherence/w1.5/non_logged": nl15,
                "eval/adherence/w1.5/logged": logged,
                "eval/adherence/w2/non_logged": nl2,
                "eval/adherence/w2/logged": 0.9,
            },
        ]

    inp = dataclasses.replace(
        _inputs({}, {}),
        sft_ablation={
            "default": [log(0.70, 0.97, 7.80, 7.50), log(0.76, 0.95, 7.70, 7.60)],
            "drop": [log(0.82, 0.95, 7.74, 7.52), log(0.82, 0.94, 7.74, 7.52), log(0.82, 0.96, 7.74, 7.52)],
            "bad": [log(0.90, 0.90, 7.50, 7.55, nl2=0.95)],
        },
        sft_ablation_args={"default": "(recipes/sft.py defaults)", "drop": "--loss.p_scene_drop 0.1", "bad": "--x 1"},
        sft_ablation_d1={"default": [6.0, 5.0], "drop": [7.0, 7.0, 7.0], "bad": [4.0]},
    )
    text = "\n".join(sft_ablation_section(inp))
    assert "| SFT row | arguments | seeds | non-logged, w = 1.5 | non-logged, w = 2 | logged (w = 1.5) |" in text
    # default: non-logged 73 ± 3 (population std), logged 96 ± 1, D1 5.50 ± 0.50, held 7.750 ± 0.050, full 7.550 ± 0.050
    assert (
        "| default | `(recipes/sft.py defaults)` | 2 | 73.0 ± 3.0 | 90.0 ± 0.0 | 96.0 ± 1.0 | 5.50 ± 0.50 | "
        "7.750 ± 0.050 | 7.550 ± 0.050 | -- | missed: non-logged |"
    ) in text
    # drop: every target met — logged (0.95 + 0.94 + 0.96) / 3 is 95% up to round-off — and its RFS is 0.010
    # held-out and 0.030 full-pool below the default's means
    assert (
        "| drop | `--loss.p_scene_drop 0.1` | 3 | 82.0 ± 0.0 | 90.0 ± 0.0 | 95.0 ± 0.8 | 7.00 ± 0.00 | 7.740 ± 0.000 | "
        "7.520 ± 0.000 | -0.010 / -0.030 | all |"
    ) in text
    # bad: logged 90% < 95%, D1 4.0 < 4.9, held-out 0.25 below the default: three targets missed
    assert "| -0.250 / +0.000 | missed: logged, D1, RFS |" in text
    assert "adaptive" not in text  # no adaptive measurements: no columns for them
    assert sft_ablation_section(_inputs({}, {})) == []

    # Under the intent-adaptive weight: the same RFS and D1, these adherence values; the default meets every
    # target with them (non-logged (0.84 + 0.86) / 2 = 85%, logged 96%), 'bad' still misses D1 and RFS, and a row
    # without the measurement says so.
    def ada(non_logged, logged):
        from dial_trl.evaluation.adherence import Adherence

        return Adherence(1.5, 0.9, logged, non_logged, {}, torch.zeros(8, 8, dtype=torch.long), {}, cfg_slope=0.75)

    inp = dataclasses.replace(
        inp, sft_adaptive={"default": [ada(0.84, 0.97), ada(0.86, 0.95)], "bad": [ada(0.95, 0.96)]}
    )
    text = "\n".join(sft_ablation_section(inp))
    assert (
        "| Δ held / full vs default | targets | non-logged, adaptive (α = 0.75) | logged, adaptive (α = 0.75) | "
        in text
    )
    assert "| -- | missed: non-logged | 85.0 ± 1.0 | 96.0 ± 1.0 | all |" in text
    assert "| -0.250 / +0.000 | missed: logged, D1, RFS | 95.0 | 96.0 | missed: D1, RFS |" in text
    assert "| -0.010 / -0.030 | all | n/a | n/a | n/a |" in text


def test_report_sums_the_logged_time_of_resumed_segments():
    from dial_trl.reproduce.run_metrics import seed_mean_curve, training_seconds

    rows = [
        {"step": 0, "time_s": 1.0},
        {"step": 5},
        {"step": 10, "time_s": 5.0},  # first process, stopped at 5 s
        {"step": 10, "time_s": 0.5},
        {"step": 20, "time_s": 3.0},
    ]  # resumed: its clock restarts
    assert training_seconds(rows) == 8.0
    assert seed_mean_curve(
        [
            [{"step": 0, "eval/rfs/held_out": 1.0}, {"step": 20, "eval/rfs/held_out": 3.0}],
            [{"step": 0, "eval/rfs/held_out": 2.0}],
        ],
        "eval/rfs/held_out",
    ) == ([0], [1.5])


def test_the_wall_time_table_gives_every_sft_ablation_run_its_logged_time():
    import dataclasses

    from dial_trl.reproduce.report import commands_and_time_section

    segments = [{"step": 10, "time_s": 30.0}, {"step": 10, "time_s": 1.0}, {"step": 20, "time_s": 12.0}]  # 42 s
    inp = dataclasses.replace(
        _inputs({}, {}),
        sft_rows={"intent": [{"step": 20, "time_s": 100.0}]},
        sft_ablation={"default": [[{"step": 20, "time_s": 100.0}], [{"step": 20, "time_s": 90.0}]], "x": [segments]},
        sft_ablation_jobs={"default": ["sft-intent", "sft-default-s1"], "x": ["sft-x"]},
        timings={"sft-intent": 0.0, "sft-default-s1": 0.0, "sft-x": 41.5},
    )
    text = "\n".join(commands_and_time_section(inp))
    assert "| sft-intent | reused | 100 |" in text
    assert "| sft-default-s1 | reused | 90 |" in text  # before: '--' (only the report's own two SFT runs had times)
    assert "| sft-x | 42 | 42 |" in text  # resumed segments summed, as for GRPO runs


def test_eval_cache_reuses_only_the_same_checkpoint_bytes_and_settings(tmp_path):
    from dial_trl.reproduce.cache import EvalCache

    ckpt = tmp_path / "a.pt"
    ckpt.write_bytes(b"weights-1")
    calls = []

    def compute():
        calls.append(1)
        time.sleep(0.05)
        return torch.tensor([float(len(calls))])

    cache = EvalCache(tmp_path / "cache")
    first = cache.get("d", [ckpt], {"benchmark": "x", "n": 4}, compute)
    spent = cache.seconds
    assert spent >= 0.05
    reader = EvalCache(tmp_path / "cache")  # a later report: reads the value and what it cost back
    assert torch.equal(reader.get("d", [ckpt], {"benchmark": "x", "n": 4}, compute), first)
    assert reader.computed == 0 and reader.seconds == pytest.approx(spent, abs=0.01)
    assert torch.equal(cache.get("d", [ckpt], {"n": 4, "benchmark": "x"}, compute), first)  # key order is irrelevant
    assert len(calls) == 1 and cache.computed == 1
    cache.get("d", [ckpt], {"benchmark": "y", "n": 4}, compute)  # another benchmark build
    ckpt.write_bytes(b"weights-2")
    assert float(EvalCache(tmp_path / "cache").get("d", [ckpt], {"benchmark": "x", "n": 4}, compute)) == 3.0
    assert len(calls) == 3


@pytest.mark.slow
def test_report_driver_smoke_writes_tables_and_figures(tmp_path, wandb_history):
    import json
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    runs, out = tmp_path / "runs", tmp_path / "reports" / "smoke"

    def report(wandb_mode="disabled", *extra):
        done = subprocess.run(
            [
                sys.executable,
                "recipes/report.py",
                "--preset",
                "smoke",
                "--runs_root",
                str(runs),
                "--reports_root",
                str(out.parent),
                *extra,
            ],
            cwd=root,
            capture_output=True,
            text=True,
            timeout=900,
            env={**os.environ, "WANDB_MODE": wandb_mode},
        )
        assert done.returncode == 0, done.stderr[-3000:]
        return done.stdout

    # Two trainings side by side (each with its share of the cores, its output in <runs>/logs/); the trainings
    # never log to W&B here (the report passes --run.wandb false); its figures do.
    report("offline", "--jobs", "2")
    images = {
        k.removesuffix("/_type")
        for r in wandb_history(runs / "report-wandb" / "smoke")
        for k, v in r.items()
        if k.endswith("/_type") and v == "image-file"
    }  # an image is a nested value: <key>/_type, /path, ...
    assert {"report/best_of_k", "report/gallery_sft", "report/training_curves"} <= images
    text = (out / "report.md").read_text()
    # --jobs 2 computed the evaluations in two worker processes first (the sequential pass then read them back)
    assert re.search(r"\| eval-workers \| \d+ \|", text) and "| eval-best-of-k | workers |" in text
    for section in (
        "Multi- vs single-intent",
        "best-of-K",
        "Diversity",
        "Commands",
        "Reward ablation",
        "Samples per intent",
        "claims, as measured",
    ):
        assert section in text
    assert "| reward-A | max | -- | standard (3, 5) s |" in text
    # 2 SFT + multi, random, none, reward-A, S1 + the SFT ablation row: eight runs, one segment each, here.
    from dial_trl.reproduce.orchestration import threads_per_job
    from dial_trl.runtime.machine import describe_machine, machine_info

    here = describe_machine({**machine_info(), "threads": threads_per_job(2)})  # --jobs 2: the cores shared out
    assert f"the trainings ran on {here} (8 run segments)." in text
    assert "## SFT ablation: what makes the intent steer" in text
    # the header lists what the smoke preset runs smaller (recipes/configs/report/smoke.yaml, sft/smoke.yaml)
    assert (
        "Reduced in this report: GRPO recipes run: multi, random, none; not run: gt, predicted, top_rater; 1 GRPO "
        "seed (claims are read against their noise with 3 or more); SFT 40 steps (recipe default 2000); GRPO 2 "
        "iterations per run (recipe default 200); best-of-K up to N = 16 proposals per scene (DIAL §4.2: 128); "
        "1 closed-loop episode per scenario (default 4)." in text
    )
    # the premise section: P1-P6 on the one SFT pair, with the same P2 as the logged trajectory's mean RFS
    assert "## Premise, before any RL" in text and "| P6 a non-logged feasible intent" in text
    premise = json.loads((out / "premise.json").read_text())
    assert len(premise["seeds"]) == 1 and 0.0 <= premise["P1"] <= 1.0
    assert (
        "| drop | `--loss.p_scene_drop 0.5` | 1 |" in text and "| default | `(recipes/sft.py defaults)` | 1 |" in text
    )
    assert "## Intent adherence" in text and "| SFT init (no RL) |" in text
    assert "| none | 1 | 16 | 16 |" in text  # the plain Flow-GRPO control in the strategy table
    assert "*The intent helps*" in text and "| none (Flow-GRPO control; NULL, noise only) |" in text
    assert any(label.startswith("grpo/none") for label in json.loads((out / "best_of_k.json").read_text())["curves"])
    for png in (
        "best_of_k.png",
        "best_of_k_margin.png",
        "training_curves.png",
        "train_vs_held.png",
        "gallery_sft.png",
        "samples_per_intent.png",
        "adherence_confusion.png",
        "closed_loop_vs_rfs.png",
    ):
        assert (out / png).stat().st_size > 1000
    # closed loop: the reference policies, both SFT models and every strategy drove; multi's episode recorded
    assert "## Closed-loop driving (highway-env)" in text
    for row in ("demonstrator", "constant_velocity", "stand_still", "SFT", "ordinary SFT", "multi", "random", "none"):
        assert f"| {row} | 1 |" in text, row
    assert (out / "closed_loop" / "merge-9000000.gif").stat().st_size > 1000
    assert "over 5 checkpoints" not in text and "Across the 5 checkpoints" in text  # 2 SFT + 3 GRPO
    bok_text = (out / "best_of_k.json").read_text()
    for curve in json.loads(bok_text)["curves"].values():
        vals = [v for v in curve.values() if v == v]
        assert all(a <= b + 1e-9 for a, b in zip(vals, vals[1:], strict=False))  # best-of-K never decreases
    cached = sorted(p.name for p in (runs / "eval-cache").iterdir())
    assert any(n.startswith("proposals-pooled-") for n in cached)
    assert any(n.startswith("diversity-") for n in cached)
    # A second run reuses every training and every evaluation: the same numbers, nothing new in the cache.
    assert report().count("reusing finished run") == 8  # 2 SFT + multi, random, none, reward-A, S1, SFT drop
    assert "--run.threads" in (runs / "logs" / "grpo-smoke-multi-s0.log").read_text()  # the side-by-side run's log
    assert (out / "best_of_k.json").read_text() == bok_text
    assert sorted(p.name for p in (runs / "eval-cache").iterdir()) == cached
    timing = re.search(r"\| eval-best-of-k \| cached \| (\d+) \|", (out / "report.md").read_text())
    assert timing is not None  # written from the cache, the table still shows what the evaluation cost


def test_intents_help_claim_against_the_seed_noise():
    from dial_trl.reproduce.claims import intents_help_claim

    # multi 8.29 (sample var 2e-4), none 8.01 (2e-4): d = 0.28, SE = sqrt(1e-4 + 1e-4) = 0.0141 -> holds
    assert "**holds** (margin +0.280 ± 0.014" in intents_help_claim([8.30, 8.28], [8.00, 8.02])
    assert "**not shown here** (margin +0.010" in intents_help_claim([8.30, 8.28], [8.31, 8.25])
    assert "**nominally holds** (margin +0.100)" in intents_help_claim([8.1], [8.0])


def test_paired_report_starts_grpo_seed_i_from_sft_seed_i_of_both_models(tmp_path, monkeypatch):
    """--paired: every seed has its own intent and ordinary SFT run (--seed i), and GRPO seed i starts from them
    (the 'none' control from the ordinary one); unpaired, every GRPO seed starts from SFT seed 0."""
    import recipes.report as report_recipe

    queued = {}

    class Planned(Exception):
        pass

    def capture(runs, **_):
        queued["runs"] = runs
        raise Planned

    monkeypatch.setattr(report_recipe, "run_recipes", capture)
    root = tmp_path / "runs"
    argv = ["--preset", "smoke", "--runs_root", str(root), "--reports_root", str(tmp_path / "reports")]
    argv += ["--strategies", "[multi, none]", "--seeds", "[0, 2]", "--reward_variants", "[]"]
    argv += ["--samples_per_intent", "[]", "--sft_ablation", "[]"]

    def plan(*extra):
        with pytest.raises(Planned):
            report_recipe.main([*argv, *extra])
        return {r.run_dir.relative_to(root).as_posix(): r for r in queued["runs"]}

    def start(run):
        args = list(run.args)
        return Path(args[args.index("--init.sft_checkpoint") + 1]).parents[1].relative_to(root).as_posix()

    def seed(run):
        args = list(run.args)
        return int(args[args.index("--seed") + 1]) if "--seed" in args else 0

    runs = plan("--paired", "true")
    sft = {k: seed(r) for k, r in runs.items() if k.startswith("sft/")}
    assert sft == {
        "sft/smoke-default": 0,
        "sft/smoke-default-uncond": 0,
        "sft/smoke-default-s2": 2,
        "sft/smoke-default-uncond-s2": 2,
    }
    assert runs["sft/smoke-default-uncond-s2"].args.count("--loss.unconditional") == 1
    assert start(runs["grpo/smoke-multi-s2"]) == "sft/smoke-default-s2"
    assert start(runs["grpo/smoke-none-s2"]) == "sft/smoke-default-uncond-s2"
    assert start(runs["grpo/smoke-multi-s0"]) == "sft/smoke-default"
    assert runs["grpo/smoke-none-s2"].after == ("sft/smoke-default-uncond-s2",)
    assert seed(runs["grpo/smoke-multi-s2"]) == 2

    runs = plan()  # unpaired: one SFT pair, every GRPO seed from it
    assert sorted(k for k in runs if k.startswith("sft/")) == ["sft/smoke-default", "sft/smoke-default-uncond"]
    assert start(runs["grpo/smoke-multi-s2"]) == "sft/smoke-default"
    assert start(runs["grpo/smoke-none-s2"]) == "sft/smoke-default-uncond"

    # a report that differs only in its GRPO settings names another report's SFT prefix: it plans that report's
    # SFT runs (reused once finished) and starts its own GRPO runs from them
    runs = plan("--name", "w2", "--sft_prefix", "smoke-", "--grpo_args", "[--sampler.window, 2]")
    assert sorted(k for k in runs if k.startswith("sft/")) == ["sft/smoke-default", "sft/smoke-default-uncond"]
    assert start(runs["grpo/w2-multi-s2"]) == "sft/smoke-default"
    assert start(runs["grpo/w2-none-s0"]) == "sft/smoke-default-uncond"
    assert runs["grpo/w2-multi-s0"].args[-4:-2] == ("--sampler.window", "2")


def test_premise_verdicts_and_table_read_each_target():
    from dial_trl.reproduce.premise import premise_markdown, premise_verdicts

    def margin(mean, se):
        return {"mean": mean, "stderr": se}

    seed = {
        "P3": {1: margin(-1.0, 0.2), 2: margin(0.3, 0.1)},  # K = 2: +0.3 > 2 * 0.1 -> above 0 beyond 2 SE
        "P4": {2: margin(0.5, 0.2)},  # +0.5 > 0.4 -> above 0
        "P5_ordinary": 0.8,
        "P5_multi": 1.7,
        "P6": 0.35,
    }
    weak = {**seed, "P3": {1: seed["P3"][1], 2: margin(0.3, 0.2)}, "P4": {2: margin(0.3, 0.2)}, "P6": 0.15}
    r = {"benchmark": [3, "abc"], "held_out_scenes": 100, "n": 2, "P1": 0.4, "P2": 8.6, "seeds": [seed, weak]}
    v = premise_verdicts(r)
    assert v["P1"] == "met"  # 40% is the target itself
    assert v["P2"] == "missed"  # 8.6 is outside 7.5-8.5
    assert v["P3"] == "missed (1 of 2 seeds above 0 beyond 2 SE)"  # the weak seed's +0.3 ± 0.4 is not
    assert v["P4"] == "missed (1 of 2 seeds not above 0)"
    assert v["P6"] == "missed"  # mean of 35% and 15% = 25% < 30%
    text = premise_markdown(r)
    assert "| P6 a non-logged feasible intent's best sample beats the best of 16 ordinary | 25.0 ± 14.1% |" in text
    one = premise_markdown({**r, "seeds": [seed]})  # one SFT seed: the mean, said to be one seed's
    assert "| P6 a non-logged feasible intent's best sample beats the best of 16 ordinary | 35.0% (one seed) |" in one
    assert "| 2 | +0.300 ± 0.200; +0.300 ± 0.400 | +0.500 ± 0.400; +0.300 ± 0.400 |" in text
    assert "| 1 | -1.000 ± 0.400; -1.000 ± 0.400 | – |" in text


def test_paired_seed_margins_use_the_per_seed_differences():
    from dial_trl.reproduce.claims import intents_help_claim, seed_margin

    a, b = [8.30, 8.10, 8.50], [8.20, 8.00, 8.42]  # differences 0.10, 0.10, 0.08: mean 0.0933, sd 0.01155
    d, se = seed_margin(a, b, paired=True)
    assert d == pytest.approx(0.09333, abs=1e-4) and se == pytest.approx(0.011547 / 3**0.5, rel=1e-3)
    assert seed_margin(a, b)[1] > 0.1  # unpaired: the seed-to-seed spread of the starts swamps the margin
    assert "**holds** (margin +0.093 ± 0.007 over paired seeds" in intents_help_claim(a, b, paired=True)
    assert "**not shown here**" in intents_help_claim(a, b)
    with pytest.raises(ValueError, match="as many seeds"):
        seed_margin(a, b[:2], paired=True)
