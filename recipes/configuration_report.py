"""The configuration of recipes/report.py: which trainings a report runs and how it evaluates them. Presets are
the YAML files in recipes/configs/report/ (quick: the README's main job; full; longtail; smoke: the tests')."""

from __future__ import annotations

import dataclasses
import re
import shlex
from pathlib import Path

from dial_trl.flow_time import NUM_STEPS
from dial_trl.reproduce.ceiling import K_GRID
from dial_trl.reproduce.launchers import CLUSTERS
from dial_trl.runtime.config import group, option
from recipes.configuration_grpo import GRPOConfig
from recipes.configuration_sft import SFTConfig

#: The single-intent GRPO recipes of DIAL §4.4 (Table 2), beside 'multi' and the plain Flow-GRPO control 'none'.
SINGLE = ("gt", "predicted", "top_rater", "random")


@dataclasses.dataclass
class LauncherConfig:
    """Where the report's trainings run (dial_trl/reproduce/launchers.py): this machine, or submitit jobs on a
    SLURM cluster (or submitit's local executor). '--launcher submitit' is short for '--launcher.kind submitit'."""

    kind: str = option(
        "local",
        "'local': child processes of the report, --jobs side by side; 'submitit': one cluster job per training "
        "(needs the [cluster] extra; run directories, logs and the checkout on a path the nodes share)",
        choices=("local", "submitit"),
    )
    cluster: str = option(
        "slurm",
        "submitit's executor: 'slurm' (sbatch), 'local' (each job a process of its own on this machine: a cluster "
        "setup tried without a cluster) or 'debug' (in the report's process)",
        choices=CLUSTERS,
    )
    partition: str = option("", "SLURM partition (empty: the cluster's default)")
    account: str = option("", "SLURM account to charge (empty: the user's default)")
    gpus_per_job: int = option(
        0, "GPUs per training job (pass the recipes' device flags in --sft_args/--grpo_args)", ge=0
    )
    cpus_per_job: int = option(
        8,
        "CPUs per training job (per rank with --launcher.ranks_per_job); each process gets as many torch threads",
        ge=1,
    )
    ranks_per_job: int = option(
        1,
        "processes per node of each training, as torchrun's --nproc_per_node: submitit starts one task per rank and "
        "the recipe joins their process group (one GPU per rank with --launcher.gpus_per_job)",
        ge=1,
    )
    nodes_per_job: int = option(1, "nodes per training job (ranks_per_job processes on each)", ge=1)
    mem_gb: float = option(32.0, "memory per training job, GiB", gt=0.0)
    timeout_min: int = option(
        240, "time limit per job, minutes; a job that reaches it is checkpointed and requeued (resumed)", ge=1
    )
    array_parallelism: int = option(64, "training jobs in flight at once", ge=1)
    retries: int = option(
        1, "times a failed job is submitted again (each resumes its run); then the report fails", ge=0
    )
    folder: str = option("", "submitit's job folders (scripts, logs, results); empty: <runs_root>/submitit")
    setup: tuple[str, ...] = option(
        (), "shell lines each SLURM job runs first, e.g. '[source /shared/dial_trl/.venv/bin/activate]'"
    )


@dataclasses.dataclass
class ReportConfig:
    preset: str = option("default", "the preset these values started from (recorded; set it with --preset)")
    name: str = option("quick", "report name: <reports-root>/<name>/report.md")
    reports_root: str = option("reports", "where reports are written")
    sft_args: tuple[str, ...] = option((), "extra arguments for both SFT runs, e.g. '[--optim.steps, 2000]'")
    grpo_args: tuple[str, ...] = option((), "extra arguments for every GRPO run")
    sft_preset: str = option("default", "recipes/sft.py preset of the intent model ('baseline' variant is derived)")
    runs_root: str = option("runs", "where trainings write their run directories")
    jobs: int = option(
        1,
        "trainings run side by side, each with cpus // jobs torch threads and its output in <runs_root>/logs/, and "
        "the evaluations the cache lacks in as many worker processes (1: one after another in this process and "
        "terminal; 2 roughly doubles throughput on 2 cores, but 1-thread results are not bit-identical to "
        "2-thread ones; see dial_trl/reproduce/orchestration.py, dial_trl/reproduce/tasks.py)",
        ge=1,
    )
    run_prefix: str = option(
        "auto", "run-directory prefix; 'auto': none for 'quick' (the README's runs), else '<name>-'"
    )
    sft_prefix: str = option(
        "auto",
        "run-directory prefix of the SFT runs; 'auto': the run prefix. Reports that differ only in --grpo_args "
        "name one SFT prefix to share their SFT models",
    )
    seeds: tuple[int, ...] = option((0,), "GRPO seeds for the multi- vs single-intent comparison")
    paired: bool = option(
        False,
        "paired over SFT seeds: GRPO seed i starts from SFT seed i of both the intent and the ordinary SFT model "
        "(runs/sft/<prefix>default[-s<i>] and <prefix>default-uncond[-s<i>], trained with --seed i), so a better "
        "start cannot pass for a better recipe, and the premise section covers every seed; false: every GRPO seed "
        "starts from SFT seed 0",
    )
    strategies: tuple[str, ...] = option(
        ("multi", *SINGLE, "none"),
        "GRPO strategies to compare; 'none' (the plain Flow-GRPO control) starts from the ordinary-SFT run",
    )
    reward_variants: tuple[str, ...] = option((), "DIAL Table 4 rows to train (multi, seed 0); main is 'multi'")
    sft_seeds: tuple[int, ...] = option(
        (0,),
        "seeds of the intent SFT recipe in the SFT ablation table (0 is the model every GRPO run starts from; seed "
        "s > 0 trains into runs/sft/<prefix>default-s<s>); the table appears with more than one seed or any "
        "--sft_ablation row",
    )
    sft_ablation: tuple[str, ...] = option(
        (),
        "SFT ablation rows, each 'NAME[@SEEDS]=ARGS': recipes/sft.py ARGS on top of the intent model's "
        "arguments, trained into runs/sft/<prefix>NAME (seed 0) and <prefix>NAME-s<seed> for each of SEEDS "
        "(comma-separated, default 0), tabled beside the default recipe: adherence, D1, RFS",
    )
    samples_per_intent: tuple[int, ...] = option((), "S sweep at C = 8 (DIAL Figure 4); S = 2 is the main run")
    best_of_k_samples: int = option(64, "N samples per held-out scene for the best-of-K curves (K <= N)")
    gallery_frames: int = option(4, "held-out frames in the gallery")
    num_steps: int = option(NUM_STEPS, "ODE steps of every evaluation decode (DIAL §4.1)")
    closed_loop_episodes: int = option(
        4, "closed-loop episodes per scenario for every compared policy (0: no closed-loop section)", ge=0
    )
    closed_loop_scenarios: tuple[str, ...] = option((), "closed-loop scenarios (default: all six)")
    closed_loop_workers: int = option(2, "closed-loop episode worker processes (1 torch thread each)", ge=1)
    launcher: LauncherConfig = group(LauncherConfig, "where the trainings run (dial_trl/reproduce/launchers.py)")
    wandb: bool = option(
        True,
        "log the report's figures and galleries to W&B as images (offline unless WANDB_MODE "
        "is set; files under <runs_root>/report-wandb/<name>)",
    )

    def check(self) -> list[str]:
        out, names = [], []
        for entry in self.sft_ablation:
            try:
                names.append(name := ablation_row(entry)[0])
            except ValueError as err:
                out.append(str(err))
                continue
            if name == "default" or name.endswith("-uncond"):
                out.append(f"--sft_ablation {entry!r}: the name {name!r} is the report's own SFT run's")
        twice = sorted({n for n in names if names.count(n) > 1})
        return out + [f"--sft_ablation: the name {n!r} is used twice" for n in twice]


#: DIAL's best-of-K proposal budget (DIAL §4.2, Figure 3): the top of the curves' K grid, 128.
DIAL_BEST_OF_K = K_GRID[-1]
#: Seeds a claim needs before it is read against its noise (mean ± std; a margin counts beyond two standard errors).
CLAIM_SEEDS = 3


def reductions(cfg: ReportConfig, sft_steps: int, grpo_iterations: int) -> list[str]:
    """What a report runs smaller than the full comparison, one phrase each, for the report's header: GRPO
    recipes left out, fewer seeds, fewer SFT steps or GRPO iterations than the recipe defaults, a smaller best-of-K
    budget than DIAL's, fewer closed-loop episodes than the default. ``sft_steps`` / ``grpo_iterations``: what the
    report's runs are configured with."""
    out, full = [], ReportConfig()  # the defaults: every recipe, the default closed loop
    missing = [s for s in full.strategies if s not in cfg.strategies]
    if missing:
        out.append(f"GRPO recipes run: {', '.join(cfg.strategies)}; not run: {', '.join(missing)}")
    if len(cfg.seeds) < CLAIM_SEEDS:
        out.append(
            f"{len(cfg.seeds)} GRPO seed{'s' if len(cfg.seeds) > 1 else ''} (claims are read against their noise "
            f"with {CLAIM_SEEDS} or more)"
        )
    if sft_steps < (default := SFTConfig().optim.steps):
        out.append(f"SFT {sft_steps} steps (recipe default {default})")
    if grpo_iterations < (default := GRPOConfig().optim.iterations):
        out.append(f"GRPO {grpo_iterations} iterations per run (recipe default {default})")
    if cfg.best_of_k_samples < DIAL_BEST_OF_K:
        out.append(f"best-of-K up to N = {cfg.best_of_k_samples} proposals per scene (DIAL §4.2: {DIAL_BEST_OF_K})")
    default_episodes = full.closed_loop_episodes
    if cfg.closed_loop_episodes < default_episodes:
        out.append(
            "no closed loop"
            if cfg.closed_loop_episodes == 0
            else f"{cfg.closed_loop_episodes} closed-loop episode{'s' if cfg.closed_loop_episodes > 1 else ''} per "
            f"scenario (default {default_episodes})"
        )
    return out


PRESETS_DIR = Path(__file__).resolve().parent / "configs" / "report"
ABLATION_ROW = re.compile(r"^(?P<name>[A-Za-z0-9][A-Za-z0-9_.-]*)(@(?P<seeds>\d+(,\d+)*))?=(?P<args>.*\S.*)$")


def ablation_row(entry: str) -> tuple[str, tuple[int, ...], list[str]]:
    """``'NAME[@SEEDS]=ARGS'`` → (name, seeds, recipes/sft.py arguments); ValueError naming the form otherwise."""
    m = ABLATION_ROW.match(entry.strip())
    if m is None:
        raise ValueError(
            f"--sft_ablation {entry!r}: expected NAME[@SEEDS]=ARGS, e.g. 'scene02@0,1,2=--loss.p_scene_drop 0.2'"
        )
    seeds = tuple(int(x) for x in m["seeds"].split(",")) if m["seeds"] else (0,)
    return m["name"], seeds, shlex.split(m["args"])
