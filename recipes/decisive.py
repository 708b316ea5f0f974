"""The decisive DIAL experiment: the same start, a pilot that makes the plain control learn, a test split never
selected on (plan and rules: reports/notes/2026-12-24-decisive-experiment-plan.md).

    python recipes/decisive.py --stage sft --seeds '[0, 1]'      # SFT seed pairs (intent model, ordinary SFT)
    python recipes/decisive.py --stage premise --seeds '[0, 1]'  # P1-P6 on the test split, before any RL
    python recipes/decisive.py --stage pilot                     # the grid on seed 0, its rule, the decision
    python recipes/decisive.py --stage compare --seeds '[0, 1]'  # multi, random, none-intent, none per seed
    python recipes/decisive.py --stage report                    # reports/decisive/report.md from the records

Every training is its own recipes/sft.py or recipes/grpo_multi_intent.py process (finished runs reused only when
they are the run asked for, interrupted ones resumed; dial_trl.reproduce.orchestration), `--jobs` of them side by
side. After each stage every run it needed has a record in <out>/records/ (dial_trl.reproduce.records): commit
those, since the report is assembled from the records alone and the run directories do not outlive the machine.
A later stage on another machine retrains the SFT models it needs (a record says what makes that bit-exact);
GRPO records name their SFT parent by checkpoint hash, so runs from two trainings of one seed never mix.
"""

from __future__ import annotations

from dial_trl.runtime.cli import interrupt_quietly  # isort: skip

interrupt_quietly("decisive")  # Ctrl-C while torch loads: one line, status 130 (dial_trl/runtime/cli.py)

from dial_trl.runtime.threads import set_wait_policy  # isort: skip

set_wait_policy()  # before torch loads: OpenMP reads its wait policy once (dial_trl/runtime/threads.py)

import dataclasses
import json
import sys
from pathlib import Path
from typing import Any

import torch

from dial_trl.benchmark.build import PRESETS, build_benchmark
from dial_trl.evaluation.decodes import decode_scores, refit_classifier
from dial_trl.reproduce.experiment import ARMS, choose, end_gain, learns, setting_name
from dial_trl.reproduce.orchestration import RecipeRun, run_recipes, threads_per_job
from dial_trl.reproduce.records import file_sha256, make_record, write_record
from dial_trl.reproduce.statistics import t_interval
from dial_trl.runtime.config import parse_config
from dial_trl.runtime.datasets import checkpoint_benchmark
from dial_trl.runtime.machine import code_version, machine_info
from dial_trl.runtime.metric_log import read_metrics
from dial_trl.runtime.policy_io import policy_from_checkpoint
from dial_trl.runtime.run_dir import CHECKPOINT_DIR, LAST
from dial_trl.splits import pool_split_masks

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from recipes.configuration_decisive import PRESETS_DIR, DecisiveConfig  # noqa: E402
from recipes.report import recipe_run  # noqa: E402

__all__ = ["DecisiveConfig", "main"]

#: The evaluation curves every record keeps (metrics.jsonl ``eval/`` names; a split a run did not score is None).
EVAL_NAMES = ("rfs/rl_train", "rfs/held_out", "rfs/test", "tr/held_out", "intent/accuracy_held_out")


def sft_run(cfg: DecisiveConfig, seed: int, model: str, threads: int) -> tuple[RecipeRun, Any]:
    """The SFT run of ``model`` ('intent' or 'ordinary') and ``seed``: the recipe's defaults on the benchmark."""
    args = ["--preset", cfg.sft_preset, "--seed", str(seed), "--run.threads", str(threads), "--run.wandb", "false"]
    args += ["--data.dataset", cfg.data, "--data.dataset_preset", cfg.dataset_preset]
    args += ["--loss.unconditional", "true"] if model == "ordinary" else []
    return recipe_run("sft.py", Path(cfg.runs_root) / f"sft-{model}-s{seed}", args)


def grpo_run(
    cfg: DecisiveConfig, name: str, parent: Path, strategy: str, seed: int, setting: dict, threads: int, *, test: bool
) -> tuple[RecipeRun, Any]:
    """A GRPO run from ``parent``'s last checkpoint with ``setting`` (lr, reward, rollout CFG weight)."""
    args = ["--preset", cfg.grpo_preset, "--init.sft_checkpoint", str(parent / CHECKPOINT_DIR / LAST)]
    args += ["--groups.strategy", strategy]
    args += ["--seed", str(seed), "--optim.iterations", str(cfg.iterations), "--optim.lr", str(setting["lr"])]
    args += ["--reward.variant", setting["reward"], "--sampler.cfg_weight", str(setting["rollout_cfg"])]
    args += ["--eval.test_split", "true" if test else "false", "--run.threads", str(threads), "--run.wandb", "false"]
    run, parsed = recipe_run("grpo_multi_intent.py", Path(cfg.runs_root) / name, args)
    return dataclasses.replace(run, after=(f"{Path(cfg.runs_root).name}/{parent.name}",)), parsed


def ensure_data(cfg: DecisiveConfig) -> None:
    build_benchmark(cfg.data, PRESETS[cfg.dataset_preset])


def checkpoint_decodes(ckpt: Path, splits: tuple[str, ...]) -> dict[str, Any]:
    """Per split, per decode: the per-scene standard RFS of one checkpoint (the decomposition of
    dial_trl.evaluation.decodes; the refit classifier learns on the RL-train pool frames)."""
    policy, payload = policy_from_checkpoint(ckpt)
    bench = checkpoint_benchmark(payload, tuple(policy.image_keys))
    masks, pool = pool_split_masks(bench), bench.pool.frames
    unconditional = bool(payload.get("unconditional") or payload["config"].get("loss", {}).get("unconditional"))
    refit = None if unconditional else refit_classifier(policy, pool[masks["rl_train"]])
    out: dict[str, Any] = {}
    for split in splits:
        scores = decode_scores(policy, pool[masks[split]], unconditional=unconditional, refit=refit)
        out[split] = {k: [round(float(x), 5) for x in v] for k, v in scores.items()}
    return out


def record_run(cfg: DecisiveConfig, run: RecipeRun, kind: str, decodes_on: tuple[str, ...], **extra: Any) -> Path:
    """Write the record of a finished run (dial_trl.reproduce.records) into <out>/records/."""
    ckpt_dir = run.run_dir / CHECKPOINT_DIR
    payload = torch.load(ckpt_dir / LAST, map_location="cpu", weights_only=True)
    checkpoints = {"last": file_sha256(ckpt_dir / LAST)}
    roles = {"last": ckpt_dir / LAST}
    parent = None
    if kind == "grpo":
        checkpoints["selected"] = file_sha256(ckpt_dir / "best.pt")
        roles["selected"] = ckpt_dir / "best.pt"
        sft_path = Path(payload["sft_checkpoint"])
        parent = {"name": sft_path.parent.parent.name, "sha256": payload.get("sft_sha256") or file_sha256(sft_path)}
        extra["selected_iteration"] = int(payload["best"]["iteration"])
    decodes = {role: checkpoint_decodes(path, decodes_on) for role, path in roles.items()} if decodes_on else None
    machines = [json.loads(line) for line in (run.run_dir / "machines.jsonl").read_text().splitlines() if line]
    record = make_record(
        name=run.run_dir.name,
        kind=kind,
        command=["python", f"recipes/{run.script}", *run.args, "--run.dir", str(run.run_dir)],
        config=payload["config"],
        commit=code_version(Path(__file__).resolve().parents[1]),
        data_hash=payload.get("dataset_hash"),
        machine={"segments": machines, "recorded_on": machine_info()},
        checkpoints=checkpoints,
        rows=read_metrics(run.run_dir),
        eval_names=EVAL_NAMES,
        parent=parent,
        decodes=decodes,
        extra=extra,
    )
    path = write_record(Path(cfg.out) / "records", record)
    print(f"[decisive] record {path}")
    return path


def sft_runs(cfg: DecisiveConfig, seeds: tuple[int, ...], threads: int) -> dict[tuple[int, str], RecipeRun]:
    return {(s, m): sft_run(cfg, s, m, threads)[0] for s in seeds for m in ("intent", "ordinary")}


def run_and_record(
    cfg: DecisiveConfig,
    sft: dict[tuple[int, str], RecipeRun],
    grpo: dict[str, tuple[RecipeRun, dict[str, Any]]],
    decodes_on: tuple[str, ...],
) -> dict[str, dict[str, Any]]:
    """Train (or reuse) ``sft`` then ``grpo`` (name -> (run, record extras)), ``cfg.jobs`` at a time, and write
    every run's record; returns the records by run name."""
    runs = [*sft.values(), *(r for r, _ in grpo.values())]
    run_recipes(runs, data=cfg.data, jobs=cfg.jobs, log_dir=Path(cfg.runs_root) / "logs")
    records = {}
    for (seed, model), run in sft.items():
        records[run.run_dir.name] = record_run(cfg, run, "sft", ("held_out", "test"), seed=seed, model=model)
    for name, (run, extra) in grpo.items():
        records[name] = record_run(cfg, run, "grpo", decodes_on, **extra)
    return records


def stage_sft(cfg: DecisiveConfig) -> None:
    run_and_record(cfg, sft_runs(cfg, cfg.seeds, threads_per_job(cfg.jobs)), {}, ())


def pilot_setting(lr: float, reward: str, rollout_cfg: float) -> dict[str, Any]:
    return {"lr": lr, "reward": reward, "rollout_cfg": rollout_cfg}


def stage_pilot(cfg: DecisiveConfig) -> dict[str, Any]:
    """The pilot's two stages and rules (the plan's addendum); writes <out>/pilot_decision.json."""
    threads, seed = threads_per_job(cfg.jobs), 0
    sft = sft_runs(cfg, (seed,), threads)
    parent = sft[(seed, "intent")].run_dir

    def grpo(arm: str, setting: dict[str, Any]) -> tuple[str, tuple[RecipeRun, dict[str, Any]]]:
        name = f"pilot-{arm}-{setting_name(**setting)}"
        run, _ = grpo_run(cfg, name, parent, ARMS[arm][0], seed, setting, threads, test=False)
        return name, (run, {"stage": "pilot", "arm": arm, "seed": seed, "setting": setting})

    order = [pilot_setting(lr, r, 1.0) for lr in sorted(cfg.pilot_lrs) for r in cfg.pilot_rewards]
    stage_a = dict(grpo("none-intent", s) for s in order)
    records = run_and_record(cfg, sft, stage_a, ("held_out",))
    sft_rec = load(records[parent.name])
    gains_a = {n: end_gain(load(records[n]), sft_rec, ARMS["none-intent"][2]) for n in stage_a}
    chosen_a = choose(gains_a, list(stage_a))
    setting = stage_a[chosen_a][1]["setting"]
    weights = sorted(cfg.pilot_rollout_weights)
    stage_b = dict(grpo("multi", {**setting, "rollout_cfg": w}) for w in weights)
    records.update(run_and_record(cfg, sft, stage_b, ("held_out",)))
    gains_b = {n: end_gain(load(records[n]), sft_rec, ARMS["multi"][2]) for n in stage_b}
    chosen_b = choose(gains_b, list(stage_b))
    decision = {
        "rule": "reports/notes/2026-12-24-decisive-experiment-plan.md, addendum",
        "stage_a": {"gains": gains_a, "chosen": chosen_a, "control_learns": learns(gains_a[chosen_a])},
        "stage_b": {"gains": gains_b, "chosen": chosen_b},
        "setting": stage_b[chosen_b][1]["setting"],
        "iterations": comparison_length(cfg, load(records[chosen_a])),
        "records": {n: str(p) for n, p in records.items()},
    }
    path = Path(cfg.out) / "pilot_decision.json"
    path.write_text(json.dumps(decision, indent=1) + "\n")
    print(f"[decisive] pilot decision {path}: setting {decision['setting']}, {decision['iterations']} iterations")
    return decision


def comparison_length(cfg: DecisiveConfig, control: dict[str, Any]) -> int:
    """The plan's length rule: 400 iterations if the chosen control's selection RFS still rose over its last 40
    iterations by more than one standard error of the per-scene mean at the end, else ``cfg.iterations``."""
    curve = control["curves"]
    at = dict(zip(curve["iteration"], curve["rfs/held_out"], strict=True))
    end = max(at)
    scores = control["decodes"]["last"]["held_out"][ARMS["none-intent"][2]]
    se = t_interval(scores)["sd"] / len(scores) ** 0.5
    return 400 if end - 40 in at and at[end] - at[end - 40] > se else cfg.iterations


def load(path: Path) -> dict[str, Any]:
    return json.loads(Path(path).read_text())


def stage_compare(cfg: DecisiveConfig) -> None:
    """The four arms per seed at the pilot's setting; each run's record holds its selected and last checkpoints'
    decodes on the selection and test splits."""
    decision = load(Path(cfg.out) / "pilot_decision.json")
    setting, threads = decision["setting"], threads_per_job(cfg.jobs)
    cfg.iterations = int(decision["iterations"])
    sft = sft_runs(cfg, cfg.seeds, threads)
    grpo = {}
    for seed in cfg.seeds:
        for arm, (strategy, model, _) in ARMS.items():
            s = setting if model == "intent" and strategy != "none" else {**setting, "rollout_cfg": 1.0}
            name = f"{arm}-s{seed}"
            run, _ = grpo_run(cfg, name, sft[(seed, model)].run_dir, strategy, seed, s, threads, test=True)
            grpo[name] = (run, {"stage": "compare", "arm": arm, "seed": seed, "setting": s})
    run_and_record(cfg, sft, grpo, ("held_out", "test"))


def stage_premise(cfg: DecisiveConfig) -> None:
    """P1-P6 on the test split with the SFT seed pairs, before any RL (tools/premise.py --split test)."""
    from dial_trl.reproduce.cache import EvalCache
    from dial_trl.reproduce.premise import measure_premise, premise_markdown

    sft = sft_runs(cfg, cfg.seeds, threads_per_job(cfg.jobs))
    run_and_record(cfg, sft, {}, ())
    ckpt = {k: r.run_dir / CHECKPOINT_DIR / LAST for k, r in sft.items()}
    result = measure_premise(
        [ckpt[(s, "intent")] for s in cfg.seeds],
        [ckpt[(s, "ordinary")] for s in cfg.seeds],
        EvalCache(Path(cfg.runs_root) / "eval-cache"),
        n=cfg.premise_n,
        jobs=cfg.jobs,
        split="test",
    )
    result["sft_sha256"] = {f"{m}-s{s}": file_sha256(p) for (s, m), p in ckpt.items()}
    name = "premise-seeds-" + "-".join(map(str, cfg.seeds))  # one file per call; the report merges them
    (Path(cfg.out) / f"{name}.json").write_text(json.dumps(result, indent=1) + "\n")
    print(premise_markdown(result))


def stage_report(cfg: DecisiveConfig) -> None:
    """report.md and its figures from <out>'s records alone (dial_trl.reproduce.experiment_report)."""
    from dial_trl.reproduce.experiment_report import write_experiment_report

    print(f"[decisive] report {write_experiment_report(cfg.out)}")


def main(argv: list[str] | None = None) -> None:
    cfg: DecisiveConfig = parse_config(DecisiveConfig, argv, presets_dir=PRESETS_DIR, description=__doc__)
    Path(cfg.out).mkdir(parents=True, exist_ok=True)
    if cfg.stage == "report":  # from the records alone: no data, no runs
        return stage_report(cfg)
    ensure_data(cfg)
    stages = {"sft": stage_sft, "premise": stage_premise, "pilot": stage_pilot, "compare": stage_compare}
    return stages[cfg.stage](cfg)


if __name__ == "__main__":
    from dial_trl.runtime.cli import run_cli

    run_cli(main, "decisive")
