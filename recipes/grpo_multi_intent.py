"""Stage 2 of DIAL: multi-intent GRPO from an SFT checkpoint (DIAL §3.2–3.4, §4.1).

    python recipes/grpo_multi_intent.py                         # main: C = 8 intents x S = 2, K = 16
    python recipes/grpo_multi_intent.py --strategy random       # a single-intent baseline (C = 1, S = 16)
    python recipes/grpo_multi_intent.py --reward-variant A      # DIAL Table 4 rows: A B C D tau0.5 mean main
    python recipes/grpo_multi_intent.py --preset smoke          # < 60 s end to end (tests)
    python recipes/grpo_multi_intent.py --resume                # continue runs/grpo/<exp_name>

Outputs in runs/grpo/<exp_name>/: config.json, metrics.jsonl (iteration-wise training and eval metrics),
checkpoints/last.pt and checkpoints/best.pt (the highest held-out RFS: the selected checkpoint), wandb/.
"""

from __future__ import annotations

from dial_trl.threads import set_wait_policy  # isort: skip

set_wait_policy()  # before torch loads: OpenMP reads its wait policy once (dial_trl/threads.py)

import dataclasses
import signal
import sys
import time
from functools import partial
from pathlib import Path

import torch
from tqdm import tqdm

from dial_trl import keys
from dial_trl.checkpoint import CheckpointError, load_checkpoint, rng_state, save_checkpoint, set_rng_state
from dial_trl.collectors.multi_intent import STRATEGIES, MultiIntentCollector, intent_layout
from dial_trl.config import RUN_OPTION_FIELDS, RunOptions, config_dict, option, parse_config, save_config
from dial_trl.data import DatasetError
from dial_trl.envs.scene_bandit import SceneBanditEnv
from dial_trl.evaluation.rfs_eval import evaluate_on_pool
from dial_trl.objectives.grpo import CLIP_EPSILON, KL_COEF, MultiIntentGRPOLoss
from dial_trl.policy.actor import IntentFlowActor, check_replay
from dial_trl.rewards.rfs import REWARD_VARIANTS, make_reward_fn
from dial_trl.run_dir import RunDirError, check_resume, record_changes
from dial_trl.threads import configure_threads
from dial_trl.training import (
    CHECKPOINT_DIR,
    LAST,
    MetricLogger,
    ensure_benchmark,
    load_policy_state,
    nonfinite_tensors,
    policy_from_checkpoint,
    pool_held_out,
    prepare_run_dir,
    record_machine,
    truncate_metrics,
)

#: Settings a resume may change (with --resume-override NAME): none alters what an iteration computes (the LR is
#: constant, so the total number of iterations only moves the end).
RESUME_OVERRIDABLE = ("iterations", "eval_every", "checkpoint_every", *RUN_OPTION_FIELDS)


@dataclasses.dataclass
class GRPOConfig(RunOptions):
    exp_name: str = option("default", "run name; outputs go to runs/grpo/<exp_name> unless --run-dir is given")
    run_dir: str = option("", "explicit run directory")
    sft_checkpoint: str = option("runs/sft/default/checkpoints/last.pt", "SFT checkpoint to start from (and the "
                                                                         "frozen reference)")
    dataset: str = option("", "benchmark directory (default: the one the SFT run trained on)")
    strategy: str = option("multi", f"intent assignment per group: {', '.join(STRATEGIES)} (DIAL §4.4)",
                           choices=STRATEGIES)
    num_intents: int = option(8, "C, intents per group for 'multi' (DIAL §3.2: 8)", ge=1, le=8)
    samples_per_intent: int = option(-1, "S; -1: 2 for multi (DIAL main, K = 16) and 16 for single-intent "
                                         "strategies (DIAL §4.4, same K)", ge=-1)
    scenes_per_batch: int = option(4, "scene groups per iteration (DIAL §4.1: batch size 4)", ge=1)
    iterations: int = option(200, "GRPO iterations (collect + update); ~5 min on 2 cores", ge=1)
    lr: float = option(1e-5, "constant Adam learning rate; DIAL's 5e-7 is for a billion-parameter VLA, ours is "
                             "sized for this 1.4 M-parameter head (clip fraction stays moderate)", gt=0.0)
    update_epochs: int = option(1, "passes over each collected batch", ge=1)
    minibatches: int = option(2, "minibatches per pass (groups are never split: at most one per scene group)",
                              ge=1)
    grad_clip: float = option(1.0, "gradient-norm clip", gt=0.0)
    sampler: str = option("cps", "stochastic sampler for rollouts (DIAL §4.1: CPS)", choices=("cps", "sde"))
    noise_level: float = option(0.5, "CPS eta (DIAL §4.1: 0.5)", gt=0.0)
    num_steps: int = option(10, "denoising steps", ge=1)
    clip_epsilon: float = option(CLIP_EPSILON, "PPO clip on the path ratio (DIAL §4.1: 0.2)", gt=0.0)
    kl_coef: float = option(KL_COEF, "beta of the k3 path-KL to the SFT reference (DIAL §4.1: 0.002)", ge=0.0)
    reward_variant: str = option("main", f"training reward (DIAL Table 4): {', '.join(REWARD_VARIANTS)}",
                                 choices=tuple(REWARD_VARIANTS))
    reward_floor: bool = option(True, "apply the floor of 4 outside every trust region to the shaped reward")
    eval_every: int = option(20, "evaluate every N iterations (and at 0 and the end)", ge=1)
    cfg_weight: float = option(1.5, "CFG weight of the deployment decode at evaluation", ge=0.0)
    checkpoint_every: int = option(20, "checkpoint every N iterations (and at the end, and on Ctrl-C)", ge=1)
    seed: int = option(0, "seed of scene order, sampling noise and the random strategy")
    resume: bool = option(False, "continue the run in the run directory from checkpoints/last.pt")
    resume_override: tuple[str, ...] = option((), "on --resume, the settings allowed to differ from the "
                                                  f"checkpoint's (logged): {', '.join(sorted(RESUME_OVERRIDABLE))}",
                                              choices=sorted(RESUME_OVERRIDABLE))

    def check(self) -> list[str]:
        """Cross-field checks (the per-field ranges are in each option)."""
        out = []
        if self.samples_per_intent == 0:
            out.append("--samples-per-intent 0: must be >= 1 (or -1 for the strategy's default)")
        return out


PRESETS = {
    "default": {},
    # smoke: tiny, and it learns: the tiny SFT model's rollouts are mostly outside every trust region, where the
    # floored reward is a flat 4.0 (zero spread, zero advantage); without the floor they are graded.
    "smoke": {"exp_name": "smoke", "sft_checkpoint": "runs/sft/smoke/checkpoints/last.pt", "iterations": 4,
              "scenes_per_batch": 2, "eval_every": 2, "checkpoint_every": 2, "num_steps": 4, "reward_floor": False,
              "lr": 1e-4},
}


def main(argv: list[str] | None = None) -> Path:
    cfg: GRPOConfig = parse_config(GRPOConfig, PRESETS, argv, __doc__)
    configure_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    if not Path(cfg.sft_checkpoint).exists():
        sys.exit(f"[grpo] no SFT checkpoint at {cfg.sft_checkpoint}: run `python recipes/sft.py` first "
                 "(or pass --sft-checkpoint PATH)")
    try:
        run_dir, lock = prepare_run_dir(cfg.run_dir or f"runs/grpo/{cfg.exp_name}", cfg.resume)
    except RunDirError as err:
        sys.exit(f"[grpo] error: {err}")
    last_path, best_path = run_dir / CHECKPOINT_DIR / LAST, run_dir / CHECKPOINT_DIR / "best.pt"
    payload, changes = None, {}
    try:  # validate everything before anything in the run directory is rewritten
        policy, sft = policy_from_checkpoint(cfg.sft_checkpoint)
        if sft.get("kind") != "sft":
            raise CheckpointError(f"{cfg.sft_checkpoint} is a {sft.get('kind', 'unknown')!r} checkpoint, not an "
                                  "SFT one: pass the runs/sft/<name>/checkpoints/last.pt of a recipes/sft.py run")
        if cfg.resume:
            payload = load_checkpoint(last_path)
            saved = {**config_dict(GRPOConfig()), **payload["config"]}  # fields added since take their defaults
            changes = check_resume(saved, config_dict(cfg), RESUME_OVERRIDABLE, cfg.resume_override)
        if cfg.dataset:
            bench = ensure_benchmark(cfg.dataset, image_keys=tuple(policy.image_keys), build_missing=False,
                                     expect_hash=payload.get("dataset_hash") if payload else None)
        else:  # the SFT run's own data, verified by content hash, never rebuilt silently
            bench = ensure_benchmark(sft["config"]["dataset"], sft["config"].get("dataset_preset", "default"),
                                     tuple(policy.image_keys), expect_hash=sft.get("dataset_hash"),
                                     build_missing=False)
    except (RunDirError, DatasetError, CheckpointError) as err:
        sys.exit(f"[grpo] error: {err}")
    if sft.get("unconditional"):
        print("[grpo] warning: the SFT checkpoint was trained without intents (ordinary-SFT baseline)")
    pool, held = bench.pool.frames, pool_held_out(bench)
    c, s = intent_layout(cfg.strategy, cfg.num_intents,
                         cfg.samples_per_intent if cfg.samples_per_intent > 0 else (2 if cfg.strategy == "multi"
                                                                                    else 16))
    env = SceneBanditEnv(pool[~held], cfg.scenes_per_batch, c * s, make_reward_fn(cfg.reward_variant, cfg.reward_floor),
                         tuple(policy.image_keys), seed=cfg.seed)
    actor = IntentFlowActor(policy, cfg.sampler, cfg.noise_level, cfg.num_steps, share_prefix=True)
    loss_fn = MultiIntentGRPOLoss(actor, cfg.clip_epsilon, cfg.kl_coef)  # reference = the SFT weights, frozen
    collector = MultiIntentCollector(env, actor, cfg.strategy, c if cfg.strategy == "multi" else cfg.num_intents,
                                     s, intent_predictor=actor.predict_intent, seed=cfg.seed)
    optimizer = torch.optim.Adam(policy.parameters(), lr=cfg.lr)
    evaluate = partial(evaluate_on_pool, policy, pool, held, cfg.cfg_weight, cfg.num_steps, False, False)

    it, best, saved_it = 0, {"rfs/held_out": -1.0, "iteration": -1}, None
    if payload is not None:
        load_policy_state(policy, payload["model"], last_path)
        optimizer.load_state_dict(payload["optimizer"])
        loss_fn.reference_params.data.update_(payload["reference"])
        collector.load_state_dict(payload["collector"])
        set_rng_state(payload["rng"], {"collector": collector.generator})
        it, best = payload["iteration"], payload["best"]
        saved_it = it
    save_config(cfg, run_dir / "config.json")
    record_changes(run_dir, it, changes)
    record_machine(run_dir, cfg.resume)
    truncate_metrics(run_dir, it if payload is not None else -1)  # a fresh start drops rows of a killed one
    if payload is not None:
        print(f"[grpo] resumed {last_path} at iteration {it}")
    logger = MetricLogger(run_dir, cfg.exp_name, config_dict(cfg), **cfg.logger_kwargs())

    def nan_stop(what: str, at: int, detail: str = "") -> None:
        bar.close()
        logger.close()
        kept = (f"The last checkpoint, with finite weights, is {last_path} (iteration {saved_it})"
                if saved_it is not None else "No checkpoint was written before it")
        sys.exit(f"[grpo] {what} at iteration {at}{detail}; stopped before it could reach a checkpoint. {kept}.")

    def checkpoint(path: Path, at: int) -> None:
        nonlocal saved_it
        bad = nonfinite_tensors({"model": policy.state_dict(), "optimizer": optimizer.state_dict()})
        if bad:  # never replace a good checkpoint with a broken one
            nan_stop(f"non-finite values in {', '.join(bad[:3])}{' ...' if len(bad) > 3 else ''}", at)
        try:
            save_checkpoint(path, {
                "kind": "grpo", "iteration": at, "model": policy.state_dict(), "model_config": sft["model_config"],
                "optimizer": optimizer.state_dict(), "reference": loss_fn.reference_params.data.to_dict(),
                "collector": dict(collector.state_dict()), "rng": rng_state({"collector": collector.generator}),
                "config": config_dict(cfg), "best": best, "sft_checkpoint": cfg.sft_checkpoint,
                "dataset_hash": bench.meta.get("content_hash")})
        except CheckpointError as err:  # e.g. a full disk: the previous checkpoint is intact
            bar.close()
            logger.close()
            sys.exit(f"[grpo] error: {err}")
        if path == last_path:
            saved_it = at

    def run_eval(at: int) -> None:
        metrics = evaluate()
        logger.log(at, {f"eval/{k}": v for k, v in metrics.items()})
        tqdm.write(f"[grpo] iteration {at}: " + ", ".join(f"{k}={v:.3f}" for k, v in metrics.items()))
        if metrics["rfs/held_out"] > best["rfs/held_out"]:
            best.update(metrics, iteration=at)
            checkpoint(best_path, at)

    stop = {"requested": False}
    signal.signal(signal.SIGINT, lambda *_: stop.update(requested=True))
    bar = tqdm(total=cfg.iterations, initial=it, desc=f"grpo {cfg.exp_name} [{cfg.strategy}]", unit="it",
               mininterval=2.0, dynamic_ncols=True)
    if it == 0:
        run_eval(0)  # the step-0 evaluation every RL peak is compared with (DIAL §4.2)
    while it < cfg.iterations:
        t0 = time.perf_counter()
        batch = collector.next()  # [G, K]: intents, chains, stored log-probs, rewards
        t_collect = time.perf_counter() - t0
        if it == 0:
            err = check_replay(actor, batch)
            tqdm.write(f"[grpo] replay check passed: max |log ratio| = {err:.2e} before the first update")
        batch.set(keys.REWARD, batch.get(("next", keys.REWARD)).squeeze(-1))
        t1 = time.perf_counter()
        stats = []
        for _ in range(cfg.update_epochs):
            for mb in torch.randperm(batch.batch_size[0], generator=collector.generator).chunk(cfg.minibatches):
                out = loss_fn(batch[mb])
                loss = out["loss_objective"] + out["loss_kl_ref"]
                if not torch.isfinite(loss):
                    nan_stop("non-finite loss", it + 1,
                             f" ({float(out['loss_objective'])} + {float(out['loss_kl_ref'])})")
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                grad_norm = torch.nn.utils.clip_grad_norm_(policy.parameters(), cfg.grad_clip)
                if not torch.isfinite(grad_norm):
                    nan_stop("non-finite gradient norm", it + 1, f" ({float(grad_norm)})")
                optimizer.step()
                stats.append({**{k: float(v.detach()) for k, v in out.items()}, "grad_norm": float(grad_norm)})
        t_update = time.perf_counter() - t1
        it += 1
        bar.update(1)
        mean = {k: sum(d[k] for d in stats) / len(stats) for k in stats[0]}
        logger.log(it, {**{f"losses/{k}": v for k, v in mean.items() if k.startswith("loss")},
                        **{f"train/{k}": v for k, v in mean.items() if not k.startswith("loss")},
                        "train/reward": batch.get(keys.REWARD).mean(), "train/rfs": batch.get(("next", "rfs")).mean(),
                        "time/collect_s": t_collect, "time/policy_s": collector.timings["policy"],
                        "time/reward_s": collector.timings["env_step"], "time/update_s": t_update})
        bar.set_postfix(reward=f"{float(batch.get(keys.REWARD).mean()):.2f}", clip=f"{mean['clip_fraction']:.2f}")
        if it % cfg.eval_every == 0 or it == cfg.iterations:
            run_eval(it)
        if it % cfg.checkpoint_every == 0 or it == cfg.iterations or stop["requested"]:
            checkpoint(last_path, it)
        if stop["requested"]:
            bar.close()
            logger.close()
            print(f"[grpo] interrupted at iteration {it}; resumable checkpoint {last_path} (rerun with --resume)")
            sys.exit(130)
    bar.close()
    logger.close(summary={f"best/{k}": v for k, v in best.items()})
    lock.release()
    print(f"[grpo] selected (best held-out) checkpoint: {best_path.resolve()} at iteration {best['iteration']}: "
          f"held-out RFS {best['rfs/held_out']:.3f}, full {best.get('rfs/full', float('nan')):.3f}")
    print(f"[grpo] run directory {run_dir.resolve()}; final checkpoint: {last_path.resolve()}")
    return best_path


if __name__ == "__main__":
    main()
