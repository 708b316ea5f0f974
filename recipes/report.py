"""Run the trainings the paper's claims need and write reports/<name>/report.md.

    python recipes/report.py --preset quick    # the README main job: 1 seed of multi, random and none, 60 iterations
    python recipes/report.py --preset full     # 3 seeds, + reward ablation (Table 4) and S sweep (Figure 4)
    python recipes/report.py --preset full-paired   # six recipes x 3 seeds, paired over SFT seeds
    python recipes/report.py --preset smoke    # seconds, on the smoke benchmark (tests)

Every training is a separate `recipes/sft.py` / `recipes/grpo_multi_intent.py` process; a finished run is reused
(only if it trained with the settings asked for now: otherwise the report stops and lists the differences) and an
interrupted one resumed, so rerunning the driver continues where it stopped. `--jobs N` runs N trainings
side by side (the two SFT runs, then the GRPO runs), each with cpus // N torch threads and its output in
<runs_root>/logs/. Then the evaluation (best-of-K ceilings, diversity, adherence, training curves, gallery) is
cached in <runs_root>/eval-cache (with --jobs N the missing entries are computed in N worker processes first), and the
report is written with its figures (dial_trl.reproduce.report). Presets: recipes/configs/report/*.yaml.
"""

from __future__ import annotations

from dial_trl.runtime.cli import interrupt_quietly  # isort: skip

interrupt_quietly("report")  # Ctrl-C while torch loads: one line, status 130 (dial_trl/runtime/cli.py)

from dial_trl.runtime.threads import set_wait_policy  # isort: skip

set_wait_policy()  # before torch loads: OpenMP reads its wait policy once (dial_trl/runtime/threads.py)

import dataclasses
import json
import shlex
import sys
from pathlib import Path
from typing import Any

from dial_trl.intents import NUM_INTENTS
from dial_trl.reproduce.cache import EvalCache
from dial_trl.reproduce.closed_loop_report import drive_report_policies
from dial_trl.reproduce.launchers import Launcher, LocalLauncher, SubmititLauncher
from dial_trl.reproduce.orchestration import RecipeRun, run_recipes, settings_check
from dial_trl.reproduce.premise import measure_premise
from dial_trl.reproduce.report import ReportInputs, write_report
from dial_trl.reproduce.run_metrics import training_machines, training_seconds
from dial_trl.reproduce.suite import evaluate_checkpoints
from dial_trl.runtime.config import config_dict, parse_config, saved_config
from dial_trl.runtime.machine import code_version
from dial_trl.runtime.metric_log import MetricLogger, read_metrics
from dial_trl.runtime.run_dir import CHECKPOINT_DIR, LAST

# The recipes run from a checkout and are not installed with dial_trl: the checkout's root makes the other
# recipes' configs importable as `recipes.<name>` when this file runs as a script.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from recipes.configuration_grpo import PRESETS_DIR as GRPO_PRESETS  # noqa: E402
from recipes.configuration_grpo import RESUME_OVERRIDABLE as GRPO_OVERRIDABLE  # noqa: E402
from recipes.configuration_grpo import GRPOConfig  # noqa: E402
from recipes.configuration_report import PRESETS_DIR, ReportConfig, ablation_row, reductions  # noqa: E402
from recipes.configuration_sft import PRESETS_DIR as SFT_PRESETS  # noqa: E402
from recipes.configuration_sft import RESUME_OVERRIDABLE as SFT_OVERRIDABLE  # noqa: E402
from recipes.configuration_sft import SFTConfig  # noqa: E402

__all__ = ["ReportConfig", "main"]

#: Run fields a reused finished run may differ in besides its recipe's resume-overridable ones: they only name
#: its directory (the report passes --run.dir itself).
NAMING_FIELDS = ("run.dir", "run.exp_name")
#: Report titles by the benchmark preset the SFT runs trained on.
BENCHMARK_NAMES = {
    "default": "the embedded benchmark",
    "smoke": "the smoke benchmark",
    "longtail": "the long-tail benchmark",
}
#: Resume-overridable fields a reused run may not differ in: where its data and starting checkpoint are.
PATH_FIELDS = ("data.dataset", "init.sft_checkpoint", "init.dataset")


def sft_seed_dir(root: Path, prefix: str, name: str, seed: int) -> Path:
    """``runs/sft/<prefix><name>`` for seed 0, ``…<name>-s<seed>`` otherwise (the GRPO runs' naming)."""
    return root / "sft" / (f"{prefix}{name}" if seed == 0 else f"{prefix}{name}-s{seed}")


#: recipe → (config class, presets, resume-overridable fields, the payload field that counts its progress)
RECIPES = {
    "sft.py": (SFTConfig, SFT_PRESETS, SFT_OVERRIDABLE, "step"),
    "grpo_multi_intent.py": (GRPOConfig, GRPO_PRESETS, GRPO_OVERRIDABLE, "iteration"),
}


def recipe_run(script: str, run_dir: Path, args: list[str]) -> tuple[RecipeRun, Any]:
    """``recipes/<script> <args>`` into ``run_dir`` as a :class:`RecipeRun` — finished at its configured length,
    reused only if it trained with these settings — and its parsed config."""
    cls, presets, overridable, progress = RECIPES[script]
    cfg = parse_config(cls, args, presets_dir=presets)
    length = cfg.optim.steps if progress == "step" else cfg.optim.iterations
    done = lambda p: p[progress] >= length  # noqa: E731
    # a reused run must have trained on the data (and from the SFT checkpoint) asked for now, although a resume may
    # follow them to a new place
    settings = settings_check(cls, cfg, (*(f for f in overridable if f not in PATH_FIELDS), *NAMING_FIELDS))

    def same(payload: dict[str, Any]) -> dict[str, tuple[Any, Any]]:  # a longer run is not the run asked for
        diff = settings(payload)
        if payload[progress] != length:
            diff[f"length ({progress}s)"] = (payload[progress], length)
        return diff

    parent = Path(cfg.init.sft_checkpoint) if progress == "iteration" else None  # GRPO: its SFT checkpoint
    return RecipeRun(script, run_dir, tuple(args), done, same, parent=parent), cfg


def sft_job(seed: int, kind: str) -> str:
    """The wall-time table's name of the report's SFT run of ``kind`` ('intent' or 'uncond') and ``seed``."""
    return f"sft-{kind}" if seed == 0 else f"sft-{kind}-s{seed}"


def command(run: RecipeRun) -> str:
    return f"python recipes/{run.script} {' '.join(run.args)} --run.dir {run.run_dir}"


def grpo_jobs(cfg: ReportConfig) -> list[tuple[str, int, list[str]]]:
    """(run name, seed, extra GRPO arguments) of every GRPO run the report needs."""
    jobs = [(s, seed, ["--groups.strategy", s, "--seed", str(seed)]) for s in cfg.strategies for seed in cfg.seeds]
    jobs += [(f"reward-{rv}", 0, ["--reward.variant", rv]) for rv in cfg.reward_variants]
    jobs += [(f"S{s}", 0, ["--groups.group_size", str(NUM_INTENTS * s)]) for s in cfg.samples_per_intent]  # K = 8·S
    return jobs


def make_launcher(cfg: ReportConfig, root: Path) -> Launcher:
    """The report's trainings on this machine (``--jobs`` side by side) or as submitit jobs (``--launcher``)."""
    lc = cfg.launcher
    if lc.kind == "local":
        return LocalLauncher(cfg.jobs)
    return SubmititLauncher(
        lc.folder or root / "submitit",
        cluster=lc.cluster,
        partition=lc.partition,
        account=lc.account,
        gpus_per_job=lc.gpus_per_job,
        cpus_per_job=lc.cpus_per_job,
        mem_gb=lc.mem_gb,
        timeout_min=lc.timeout_min,
        array_parallelism=lc.array_parallelism,
        retries=lc.retries,
        setup=lc.setup,
        ranks_per_job=lc.ranks_per_job,
        nodes_per_job=lc.nodes_per_job,
    )


@dataclasses.dataclass
class ReportPlan:
    """Every training a report needs, named and queued: the SFT seed pairs, the GRPO variants (name → one run
    directory per seed), the SFT ablation rows, the commands shown in the report and the one queue of both stages."""

    prefix: str
    data: Path
    pairs: dict[int, dict[str, RecipeRun]]  # SFT seed → kind ('intent', 'uncond') → run
    variants: dict[str, list[Path]]
    ablation: dict[str, list[Path]]
    ablation_args: dict[str, str]
    ablation_jobs: dict[str, list[str]]  # the wall-time table's name of each ablation run
    queue: dict[str, RecipeRun]
    commands: list[str]
    sft_cfg: Any
    grpo_cfg: Any

    @property
    def sft_dirs(self) -> dict[str, Path]:
        return {kind: run.run_dir for kind, run in self.pairs[0].items()}

    def run_dirs(self) -> list[Path]:
        """Every run once, in queue order."""
        return list(
            dict.fromkeys(
                [
                    *(r.run_dir for runs in self.pairs.values() for r in runs.values()),
                    *(d for dirs in self.variants.values() for d in dirs),
                    *(d for dirs in self.ablation.values() for d in dirs),
                ]
            )
        )


def plan_runs(cfg: ReportConfig, root: Path, threads: list[str]) -> ReportPlan:
    """The report's trainings (:class:`ReportPlan`); ``threads``: the ``--run.threads`` arguments every run gets."""
    commands: list[str] = []
    # 1. SFT: intent-conditioned and ordinary (no intents); one pair per GRPO seed when paired.
    prefix = cfg.run_prefix if cfg.run_prefix != "auto" else ("" if cfg.name == "quick" else f"{cfg.name}-")
    sft_prefix = prefix if cfg.sft_prefix == "auto" else cfg.sft_prefix
    sft_seeds = sorted({0, *cfg.seeds}) if cfg.paired else [0]
    pairs: dict[int, dict[str, RecipeRun]] = {}
    for seed in sft_seeds:
        for kind, name in (("intent", "default"), ("uncond", "default-uncond")):
            uncond = ["--loss.unconditional", "true"] if kind == "uncond" else []
            seeded = ["--seed", str(seed)] if seed else []
            args = ["--preset", cfg.sft_preset, *uncond, *threads, *cfg.sft_args, *seeded]
            run, sft_cfg = recipe_run("sft.py", sft_seed_dir(root, sft_prefix, name, seed), args)
            pairs.setdefault(seed, {})[kind] = run
            commands.append(command(run))
    # 2. GRPO variants, each from the intent SFT checkpoint (the 'none' control from the ordinary one) of seed 0,
    # or of their own seed when paired.
    variants: dict[str, list[Path]] = {}
    stage2_runs = {}  # the GRPO runs, then the SFT ablation's (queued after the two SFT runs)
    for name, seed, extra in grpo_jobs(cfg):
        d = root / "grpo" / f"{prefix}{name}-s{seed}"
        origin = pairs[seed if cfg.paired else 0]["uncond" if name == "none" else "intent"]
        start = origin.run_dir / CHECKPOINT_DIR / LAST
        args = ["--init.sft_checkpoint", str(start), *extra, *threads, *cfg.grpo_args, "--run.wandb", "false"]
        run, grpo_cfg = recipe_run("grpo_multi_intent.py", d, args)
        stage2_runs[f"grpo-{name}-s{seed}"] = dataclasses.replace(run, after=(origin.name,))
        commands.append(command(run))
        variants.setdefault(name, []).append(d)
    # 3. The SFT ablation: more seeds of the intent recipe and variants of it, queued after the GRPO runs
    # (nothing else starts from them).
    ablation: dict[str, list[Path]] = {}
    ablation_args: dict[str, str] = {}
    ablation_jobs: dict[str, list[str]] = {}
    if cfg.sft_ablation or len(cfg.sft_seeds) > 1:
        rows = [("default", tuple(cfg.sft_seeds), []), *(ablation_row(e) for e in cfg.sft_ablation)]
        for name, seeds, row_args in rows:
            ablation_args[name] = shlex.join(row_args) if row_args else "(recipes/sft.py defaults)"
            for seed in seeds:
                d = sft_seed_dir(root, sft_prefix, name, seed)
                own = name == "default" and seed in pairs  # one of the report's own SFT runs, queued above
                job = sft_job(seed, "intent") if own else f"sft-{d.name}"
                ablation.setdefault(name, []).append(d)
                ablation_jobs.setdefault(name, []).append(job)
                if own:
                    continue
                args = ["--preset", cfg.sft_preset, *threads, *cfg.sft_args, *row_args]
                run, _ = recipe_run("sft.py", d, args + (["--seed", str(seed)] if seed else []))
                stage2_runs[job] = run
                commands.append(command(run))
    # One queue for both stages: a GRPO run starts as soon as its SFT run has finished and a slot is free (the
    # `none` control beside the longer intent SFT run, the ablation's SFT runs whenever nothing else is ready).
    queue = {**{sft_job(seed, kind): r for seed, runs in pairs.items() for kind, r in runs.items()}, **stage2_runs}
    return ReportPlan(
        prefix,
        Path(sft_cfg.data.dataset),
        pairs,
        variants,
        ablation,
        ablation_args,
        ablation_jobs,
        queue,
        commands,
        sft_cfg,
        grpo_cfg,
    )


def report_inputs(
    cfg: ReportConfig, plan: ReportPlan, invocation: str, timings: dict, results: Any, premise: Any, closed: dict
) -> ReportInputs:
    """Everything the report is written from: the runs' metrics, the evaluations, the premise, the closed loop."""
    variants = plan.variants
    layouts = {
        name: saved_config(GRPOConfig, json.loads((dirs[0] / "config.json").read_text())).groups.layout()
        for name, dirs in variants.items()
    }
    sft_cfg = plan.sft_cfg
    return ReportInputs(
        name=cfg.name,
        invocation=invocation,
        seeds=cfg.seeds,
        strategies=cfg.strategies,
        best_of_k_samples=cfg.best_of_k_samples,
        sft_rows={k: read_metrics(d) for k, d in plan.sft_dirs.items()},
        runs={name: [read_metrics(d) for d in dirs] for name, dirs in variants.items()},
        layouts=layouts,
        diversity=results.diversity,
        adherence=results.adherence,
        per_scene=results.per_scene,
        logged_scenes=results.logged_scenes,
        ks=results.ks,
        commands=plan.commands,
        timings={**timings, **results.timings},
        eval_seconds=results.eval_seconds,
        machines=training_machines(plan.run_dirs()),
        code_version=code_version(),
        sft_ablation={name: [read_metrics(d) for d in dirs] for name, dirs in plan.ablation.items()},
        sft_ablation_args=plan.ablation_args,
        sft_ablation_jobs=plan.ablation_jobs,
        sft_ablation_d1={name: ds["D1"] for name, ds in results.sft_diversity.items()},
        adaptive=results.adaptive,
        sft_adaptive=results.sft_adaptive,
        premise=premise,
        paired=cfg.paired,
        other_training_seconds={
            sft_job(seed, kind): training_seconds(read_metrics(run.run_dir))
            for seed, runs in plan.pairs.items()
            if seed
            for kind, run in runs.items()
        },
        reductions=reductions(cfg, sft_cfg.optim.steps, plan.grpo_cfg.optim.iterations),
        benchmark=BENCHMARK_NAMES.get(sft_cfg.data.dataset_preset, f"the {sft_cfg.data.dataset_preset} benchmark"),
        **closed,
    )


def main(argv: list[str] | None = None) -> Path:
    cfg: ReportConfig = parse_config(ReportConfig, argv, presets_dir=PRESETS_DIR, description=__doc__)
    invocation = shlex.join(["python", "recipes/report.py", *(sys.argv[1:] if argv is None else argv)])
    out, root = Path(cfg.reports_root) / cfg.name, Path(cfg.runs_root)
    out.mkdir(parents=True, exist_ok=True)
    # side by side, every training gets its share of the cores (the flag is then in the recorded commands too);
    # a cluster job its CPUs
    launcher = make_launcher(cfg, root)
    threads = (
        [] if launcher.parallel == 1 and cfg.launcher.kind == "local" else ["--run.threads", str(launcher.threads())]
    )
    plan = plan_runs(cfg, root, threads)
    spent = run_recipes(list(plan.queue.values()), data=plan.data, log_dir=root / "logs", launcher=launcher)
    timings = {key: spent[r.name] for key, r in plan.queue.items()}

    # Evaluation on the held-out split, then the report; with submitit, each evaluation the cache lacks is a job.
    eval_launcher = launcher if cfg.launcher.kind == "submitit" else None
    sft_dirs = plan.sft_dirs
    results = evaluate_checkpoints(
        sft_ckpt=sft_dirs["intent"] / CHECKPOINT_DIR / LAST,
        uncond_ckpt=sft_dirs["uncond"] / CHECKPOINT_DIR / LAST,
        variants=plan.variants,
        best_of_k_samples=cfg.best_of_k_samples,
        num_steps=cfg.num_steps,
        gallery_frames=cfg.gallery_frames,
        cache=EvalCache(root / "eval-cache"),
        out=out,
        jobs=cfg.jobs,
        sft_variants=plan.ablation,
        launcher=eval_launcher,
    )
    premise = None  # DIAL's premise before any RL, on every SFT seed pair (dial_trl/reproduce/premise.py)
    if cfg.best_of_k_samples >= 16 and cfg.best_of_k_samples % NUM_INTENTS == 0:
        premise = measure_premise(
            [runs["intent"].run_dir / CHECKPOINT_DIR / LAST for runs in plan.pairs.values()],
            [runs["uncond"].run_dir / CHECKPOINT_DIR / LAST for runs in plan.pairs.values()],
            EvalCache(root / "eval-cache"),
            n=cfg.best_of_k_samples,
            num_steps=cfg.num_steps,
            jobs=cfg.jobs,
            launcher=eval_launcher,
        )
        (out / "premise.json").write_text(json.dumps(premise, indent=1))
    closed = drive_report_policies(
        root / "closed_loop" / f"report-{cfg.name}",
        plan.prefix,
        sft_dirs,
        plan.variants,
        out,
        episodes_per_scenario=cfg.closed_loop_episodes,
        scenarios=cfg.closed_loop_scenarios,
        strategies=cfg.strategies,
        workers=cfg.closed_loop_workers,
    )
    report = write_report(report_inputs(cfg, plan, invocation, timings, results, premise, closed), out)
    print(f"[report] wrote {report.resolve()}")
    if cfg.wandb:  # the figures as W&B images (offline unless WANDB_MODE says otherwise), never under reports/
        (wandb_dir := root / "report-wandb" / cfg.name).mkdir(parents=True, exist_ok=True)
        logger = MetricLogger(wandb_dir, f"report-{cfg.name}", config_dict(cfg), group=cfg.name)
        logger.log_images(0, {f"report/{p.stem}": p for p in sorted(out.glob("*.png"))})
        logger.close()
    return report


if __name__ == "__main__":
    from dial_trl.runtime.cli import run_cli

    run_cli(main, "report")
