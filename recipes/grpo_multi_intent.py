"""Stage 2 of DIAL: multi-intent GRPO from an SFT checkpoint (DIAL §3.2–3.4, §4.1).

    python recipes/grpo_multi_intent.py                                  # main: C = 8 intents x S = 2, K = 16
    python recipes/grpo_multi_intent.py --groups.strategy random         # a single-intent baseline (C = 1, S = 16)
    python recipes/grpo_multi_intent.py --reward.variant A               # DIAL Table 4 rows: A B C D tau0.5 mean main
    python recipes/grpo_multi_intent.py --preset smoke                   # < 60 s end to end (tests)
    python recipes/grpo_multi_intent.py --run.resume true                # continue runs/grpo/<exp_name>
    python recipes/grpo_multi_intent.py --config_path runs/grpo/default/config.json   # a saved config, reproduced
    torchrun --standalone --nproc_per_node 2 recipes/grpo_multi_intent.py    # 2 processes, 2 scene groups each

Presets are the YAML files in recipes/configs/grpo/. Outputs in runs/grpo/<exp_name>/: config.json (the resolved
config, a valid --config_path), metrics.jsonl (iteration-wise training and eval metrics), checkpoints/last.pt and
checkpoints/best.pt (the highest held-out RFS: the selected checkpoint), wandb/.

Under torchrun each rank collects its share of the iteration's scene groups (a group's K samples never span two
ranks, so advantages stay local), replays its own chains and the frozen reference on them, and the ranks' loss
gradients are summed with one all-reduce, each weighted by its share of the minibatch; every random number is
drawn for the global batch on every rank, so the update is the single-process one at any world size and a
checkpoint resumes at another (dial_trl/runtime/distributed.py). The evaluation is sharded over the ranks (each decodes
its share of the pool frames); rank 0 writes the run directory.
"""

from __future__ import annotations

from dial_trl.runtime.cli import interrupt_quietly  # isort: skip

interrupt_quietly("grpo_multi_intent")  # Ctrl-C while torch loads: one line, status 130 (dial_trl/runtime/cli.py)

from dial_trl.runtime.threads import set_wait_policy  # isort: skip

set_wait_policy()  # before torch loads: OpenMP reads its wait policy once (dial_trl/runtime/threads.py)

import sys
from pathlib import Path

from torchrl._utils import timeit

from dial_trl import keys
from dial_trl.evaluation.adherence import console_summary
from dial_trl.policy.actor import check_replay
from dial_trl.runtime.config import parse_config
from dial_trl.runtime.datasets import grpo_benchmark
from dial_trl.runtime.distributed import Distributed, init_distributed, shutdown
from dial_trl.runtime.policy_io import export_pretrained, load_policy_state, policy_from_checkpoint
from dial_trl.runtime.run_dir import CHECKPOINT_DIR
from dial_trl.runtime.run_loop import TrainingRun
from dial_trl.splits import grpo_splits

# The recipes run from a checkout (not installed with dial_trl): its root makes `recipes.<name>` importable.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from recipes import grpo_parts  # noqa: E402
from recipes.configuration_grpo import PRESETS_DIR, RESUME_OVERRIDABLE, GRPOConfig, null_decode  # noqa: E402
from recipes.grpo_parts import (  # noqa: E402
    UNCONDITIONAL_WARNING,
    evaluate,
    iteration_metrics,
    make_parts,
    outcome,
    restore,
    sft_identity,
    update_on,
)

__all__ = ["PRESETS_DIR", "RESUME_OVERRIDABLE", "GRPOConfig", "main"]


def open_run(argv: list[str] | None) -> tuple[GRPOConfig, Distributed, TrainingRun]:
    """The config from the command line, the process group (torchrun; the scene groups shared over its ranks) and
    the run directory (resumed with its checkpoint checked against the config)."""
    cfg: GRPOConfig = parse_config(
        GRPOConfig,
        argv,
        presets_dir=PRESETS_DIR,
        description=__doc__,
        epilog=f"resume-overridable: {', '.join(RESUME_OVERRIDABLE)}",
    )
    if not Path(cfg.init.sft_checkpoint).exists():
        sys.exit(
            f"[grpo] no SFT checkpoint at {cfg.init.sft_checkpoint}: run `python recipes/sft.py` first "
            "(or pass --init.sft_checkpoint PATH)"
        )
    try:
        dist = init_distributed(cfg.run.device, timeout_s=cfg.run.collective_timeout_s)
        dist.shard(cfg.groups.scenes_per_batch, "--groups.scenes_per_batch (scene groups per iteration, all ranks)")
    except (ValueError, RuntimeError) as err:
        raise SystemExit(f"[grpo] error: {err}") from err
    run = TrainingRun.open(
        "grpo",
        cfg,
        default_dir=f"runs/grpo/{cfg.run.exp_name}",
        resume_overridable=RESUME_OVERRIDABLE,
        unit="iteration",
        dist=dist,
    )
    return cfg, dist, run


def main(argv: list[str] | None = None) -> Path:
    cfg, dist, run = open_run(argv)
    payload, best_path = run.payload, run.run_dir / CHECKPOINT_DIR / "best.pt"
    with run.validating():  # everything is validated before anything in the run directory is rewritten
        policy, sft = policy_from_checkpoint(cfg.init.sft_checkpoint, kind="sft")
        own = payload.get("dataset_hash") if payload else None  # a resume continues on its own data
        bench = grpo_benchmark(sft, cfg.init.sft_checkpoint, tuple(policy.image_keys), cfg.init.dataset, own)
        pool, split = bench.pool.frames, grpo_splits(bench)  # RL-train, held-out (selection) and test frames
        unconditional = bool(sft.get("unconditional"))
        decode_null = null_decode(cfg.eval.decode, cfg.groups.strategy, unconditional)
        sft_sha256 = sft_identity(cfg, payload)  # a resume refuses an SFT checkpoint retrained at its path
    held, test = split["held_out"], (split["test"] if split["test"].any() and cfg.eval.test_split else None)
    if unconditional and cfg.groups.strategy != "none" and dist.is_main:
        print(UNCONDITIONAL_WARNING)

    # Env over the RL-train scenes, actor, loss (reference = the SFT weights, frozen), collector, optimizer, buffer.
    parts = make_parts(cfg, policy, pool[split["rl_train"]], dist, sft_sha256)
    optim, collector = cfg.optim, parts.collector
    it, best = 0, {"rfs/held_out": -1.0, "iteration": -1}
    if payload is not None:
        with run.validating():
            load_policy_state(policy, payload["model"], run.last_path)
        restore(parts, payload)
        it, best = payload["iteration"], payload["best"]
    run.start(
        it,
        total=optim.iterations,
        desc=f"grpo {cfg.run.exp_name} [{cfg.groups.strategy}]",
        saved_at=it if payload is not None else None,
    )

    def checkpoint(path: Path, at: int) -> None:  # the state, written only once its model and optimizer are finite
        data_hash, finite = (
            bench.meta.get("content_hash"),
            {"model": policy.state_dict(), "optimizer": parts.optimizer.state_dict()},
        )
        run.save(path, lambda: grpo_parts.payload(parts, cfg, at, best, sft, data_hash), at=at, finite=finite)

    def run_eval(at: int) -> None:
        with timeit("eval"):  # sharded over the ranks; every rank gets the metrics, keeps the same best
            metrics = evaluate(cfg, policy, pool, held, test, decode_null, dist)
        run.log(at, {f"eval/{k}": v for k, v in metrics.items()})
        if dist.is_main:
            run.bar.write(f"[grpo] iteration {at}: " + console_summary(metrics, cfg.eval.cfg_weight))
        if metrics["rfs/held_out"] > best["rfs/held_out"]:
            best.update(metrics, iteration=at)
            checkpoint(best_path, at)

    if it == 0:
        run_eval(0)  # the step-0 evaluation every RL peak is compared with (DIAL §4.2)
    while it < optim.iterations:
        timeit.erase()
        with timeit("collect"):
            batch = collector.next()  # [G, K]: intents, chains, stored log-probs, rewards
        if it == 0:
            err = dist.max(check_replay(parts.actor, batch))
            if dist.is_main:
                run.bar.write(f"[grpo] replay check passed: max |log ratio| = {err:.2e} before the first update")
        batch.set(keys.REWARD, batch.get(("next", keys.REWARD)).squeeze(-1))
        with timeit("update"):
            stats = update_on(batch, parts, optim, run, dist, it)
        it += 1
        run.bar.update(1)
        if it % cfg.run.log_every == 0 or it == optim.iterations:
            run.log(it, iteration_metrics(stats, batch, parts, timeit.todict(percall=False), dist))
        clip = sum(d["clip_fraction"] for d in stats) / len(stats)
        run.bar.set_postfix(reward=f"{float(batch.get(keys.REWARD).mean()):.2f}", clip=f"{clip:.2f}")
        if it % cfg.eval.every == 0 or it == optim.iterations:
            run_eval(it)
        run.step_done(
            it,
            every=cfg.run.checkpoint_every,
            total=optim.iterations,
            checkpoint=lambda at: checkpoint(run.last_path, at),
        )
    run.finish(summary={f"best/{k}": v for k, v in best.items()})
    shutdown(dist)
    if dist.is_main:
        print(outcome(run, best_path, best, exported=export_pretrained(best_path)))
    return best_path


if __name__ == "__main__":
    from dial_trl.runtime.cli import run_cli

    run_cli(main, "grpo_multi_intent")
