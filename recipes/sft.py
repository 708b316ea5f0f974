"""Stage 1 of DIAL: intent-conditioned CFG imitation on the LeRobot benchmark (DIAL §3.1, §4.1).

    python recipes/sft.py                          # default: ~8 min on 2 CPU cores
    python recipes/sft.py --preset baseline        # ordinary SFT (no intents): the mode-collapse baseline
    python recipes/sft.py --preset smoke           # < 60 s end to end (tests)
    python recipes/sft.py --optim.steps 2000 --optim.lr 1e-3   # any field can be overridden; --help lists them
    python recipes/sft.py --run.resume true        # continue runs/sft/<exp_name> from its last checkpoint
    python recipes/sft.py --config_path runs/sft/default/config.json   # a saved config, reproduced
    torchrun --standalone --nproc_per_node 2 recipes/sft.py   # 2 processes (DDP; gloo on CPU, NCCL on GPUs)

Presets are the YAML files in recipes/configs/sft/ (each holds only what it changes). Outputs in
runs/sft/<exp_name>/: config.json (the resolved config, a valid --config_path), metrics.jsonl,
checkpoints/last.pt, wandb/ (offline).
"""

from __future__ import annotations

from dial_trl.runtime.cli import interrupt_quietly  # isort: skip

interrupt_quietly("sft")  # Ctrl-C while torch loads: one line, status 130 (dial_trl/runtime/cli.py)

from dial_trl.runtime.threads import set_wait_policy  # isort: skip

set_wait_policy()  # before torch loads: OpenMP reads its wait policy once (dial_trl/runtime/threads.py)

import dataclasses
import sys
from pathlib import Path

import torch

from dial_trl import keys
from dial_trl.data import intent_weights
from dial_trl.evaluation.adherence import console_summary
from dial_trl.evaluation.rfs_eval import evaluate_on_pool
from dial_trl.intents import ambiguous_labels
from dial_trl.objectives.flow_matching import FlowMatchingLoss
from dial_trl.policy.normalizer import fit_normalizer
from dial_trl.runtime.checkpoint import rng_state, set_rng_state
from dial_trl.runtime.config import config_dict, parse_config
from dial_trl.runtime.datasets import ensure_benchmark
from dial_trl.runtime.distributed import init_distributed, shutdown
from dial_trl.runtime.policy_io import export_pretrained, load_policy_state, make_policy
from dial_trl.runtime.run_loop import TrainingRun
from dial_trl.runtime.schedule import warmup_cosine
from dial_trl.runtime.sharding import global_slice
from dial_trl.splits import pool_split_masks

# The recipes run from a checkout (not installed with dial_trl): its root makes `recipes.<name>` importable.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from recipes.configuration_sft import PRESETS_DIR, RESUME_OVERRIDABLE, SFTConfig  # noqa: E402

__all__ = ["PRESETS_DIR", "RESUME_OVERRIDABLE", "SFTConfig", "main"]


def main(argv: list[str] | None = None) -> Path:
    cfg: SFTConfig = parse_config(
        SFTConfig,
        argv,
        presets_dir=PRESETS_DIR,
        description=__doc__,
        epilog=f"resume-overridable: {', '.join(RESUME_OVERRIDABLE)}",
    )
    try:
        dist = init_distributed(cfg.run.device, timeout_s=cfg.run.collective_timeout_s)
        shard = dist.shard(cfg.optim.batch_size, "--optim.batch_size (the global batch)")
    except (ValueError, RuntimeError) as err:
        raise SystemExit(f"[sft] error: {err}") from err
    run = TrainingRun.open(
        "sft",
        cfg,
        default_dir=f"runs/sft/{cfg.run.exp_name}",
        resume_overridable=RESUME_OVERRIDABLE,
        unit="step",
        dist=dist,
    )
    payload = run.payload
    with run.validating():  # everything is validated before anything in the run directory is rewritten
        bench = ensure_benchmark(
            cfg.data.dataset,
            cfg.data.dataset_preset,
            cfg.data.image_keys,
            build_missing=payload is None,
            expect_hash=payload.get("dataset_hash") if payload else None,
        )
    train, pool, split = bench.train.frames, bench.pool.frames, pool_split_masks(bench)
    held, test = split["held_out"], (split["test"] if split["test"].any() else None)  # test: builds that have one
    train.set(keys.COUNTERFACTUAL, torch.zeros(train.batch_size[0], dtype=torch.bool))
    if bench.counterfactual is not None and cfg.data.counterfactual and not cfg.loss.unconditional:
        demos = bench.counterfactual.frames
        demos.set(keys.COUNTERFACTUAL, torch.ones(demos.batch_size[0], dtype=torch.bool))
        print(f"[sft] + {demos.batch_size[0]} counterfactual demonstrations ({bench.meta['counterfactual_dir']})")
        train = torch.cat([train, demos.select(*train.keys(include_nested=True, leaves_only=True))])
    if cfg.data.label_margin > 0 and not cfg.loss.unconditional:
        ambiguous = ambiguous_labels(train[keys.ACTION].float(), train[keys.INIT_SPEED], cfg.data.label_margin)
        ambiguous &= ~train[keys.COUNTERFACTUAL]
        train.set(keys.AMBIGUOUS_INTENT, ambiguous)
        print(
            f"[sft] {int(ambiguous.sum())} of {train.batch_size[0]} frames have an ambiguous intent label (margin "
            f"{cfg.data.label_margin:g}): NULL branch only"
        )
    weights = intent_weights(train[keys.INTENT].reshape(-1), cfg.data.intent_balance)

    # Model, loss, optimizer (DIAL §3.1).
    model_config = {**dataclasses.asdict(cfg.model), "image_keys": list(cfg.data.image_keys)}
    model_config["image_encoder"] = model_config.pop("encoder")  # dial_trl.policy.encoders.ImageEncoderSpec
    with run.validating():  # a model too large for this machine is one line, before anything is written
        policy = make_policy(model_config, fit_normalizer(train))  # the statistics of what it trains on
    policy.set_precision(cfg.precision).set_kernels(cfg.kernels)
    loss_fn = FlowMatchingLoss(policy, **dataclasses.asdict(cfg.loss))
    policy.to(dist.device)
    train_loss = loss_fn
    if dist.enabled:  # DDP over the loss module: its forward runs the policy, its backward all-reduces gradients
        from torch.nn.parallel import DistributedDataParallel

        train_loss = DistributedDataParallel(loss_fn)
    optim = cfg.optim
    optimizer = torch.optim.AdamW(
        policy.parameters(), lr=optim.lr, betas=optim.betas, eps=optim.eps, weight_decay=optim.weight_decay
    )
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda s: warmup_cosine(s, optim.warmup_steps, optim.steps)
    )
    batches = torch.Generator().manual_seed(cfg.seed)
    step, last_eval = 0, {}
    if payload is not None:
        with run.validating():
            load_policy_state(policy, payload["model"], run.last_path)
        optimizer.load_state_dict(payload["optimizer"])
        scheduler.load_state_dict(payload["scheduler"])
        set_rng_state(payload["rng"], {"batches": batches})
        step, last_eval = payload["step"], payload.get("metrics", {})
    run.start(step, total=optim.steps, desc=f"sft {cfg.run.exp_name}", saved_at=step if payload is not None else None)
    print(
        f"[sft] {sum(p.numel() for p in policy.parameters()) / 1e6:.2f} M parameters, "
        f"{train.batch_size[0]} training frames, {pool.batch_size[0]} pool frames ({int(held.sum())} held out)"
    )

    def checkpoint(at: int) -> None:
        run.save(
            run.last_path,
            lambda: {
                "kind": "sft",
                "step": at,
                "model": policy.state_dict(),
                "optimizer": optimizer.state_dict(),
                "model_config": model_config,
                "scheduler": scheduler.state_dict(),
                "rng": rng_state({"batches": batches}),
                "config": config_dict(cfg),
                "metrics": last_eval,
                "unconditional": cfg.loss.unconditional,
                "dataset": str(cfg.data.dataset),
                "dataset_preset": cfg.data.dataset_preset,
                "dataset_hash": bench.meta.get("content_hash"),
            },
            at=at,
            finite={"model": policy.state_dict(), "optimizer": optimizer.state_dict()},
        )

    while step < optim.steps:
        # The batch is drawn here, not by a torch sampler: RandomSampler draws its indices 32 at a time from the
        # generator (another sequence than one randint per batch, so every committed run's batches would change),
        # and under torchrun every rank draws the *global* batch and keeps its slice (runtime/distributed.py),
        # which DistributedSampler's sharding does not give. WeightedRandomSampler is this multinomial draw.
        if weights is None:
            idx = torch.randint(0, train.batch_size[0], (optim.batch_size,), generator=batches)
        else:
            idx = torch.multinomial(weights, optim.batch_size, replacement=True, generator=batches)
        batch = train[idx]
        if (
            dist.enabled
        ):  # every rank draws the global batch's randomness, keeps its slice (dial_trl.runtime.distributed)
            batch = global_slice(batch, loss_fn, shard, dist.world_size)
        out = train_loss(batch.to(dist.device))
        loss = out["loss_flow"] + out["loss_intent"]
        if dist.enabled:
            reduced = dist.mean({k: out[k].detach() for k in out.keys()})
            out = {k: torch.tensor(v) for k, v in reduced.items()}
        if not torch.isfinite(out["loss_flow"] + out["loss_intent"]):
            detail = f" (flow {out['loss_flow'].item()}, intent {out['loss_intent'].item()})"
            run.nan_stop("non-finite loss", step + 1, detail)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(policy.parameters(), optim.grad_clip)
        run.check_finite(step + 1, **{"gradient norm": grad_norm})
        optimizer.step()
        scheduler.step()
        step += 1
        run.bar.update(1)
        if step % cfg.run.log_every == 0:
            run.log(
                step,
                {
                    "losses/flow": out["loss_flow"],
                    "losses/intent": out["loss_intent"],
                    "train/intent_accuracy": out["intent_accuracy"],
                    "train/grad_norm": grad_norm,
                    "train/cfg_drop_fraction": out["cfg_drop_fraction"],
                    "charts/lr": scheduler.get_last_lr()[0],
                },
            )
            run.bar.set_postfix(flow=f"{out['loss_flow'].item():.3f}", intent=f"{out['loss_intent'].item():.3f}")
        if step % cfg.eval.every == 0 or step == optim.steps:
            last_eval = evaluate_on_pool(  # sharded over the ranks (each decodes its share of the frames)
                policy,
                pool,
                held,
                cfg_weight=cfg.eval.cfg_weight,
                num_steps=cfg.eval.num_steps,
                unconditional=cfg.loss.unconditional,
                adherence_weights=cfg.eval.adherence_weights,
                adherence_slopes=cfg.eval.adherence_slopes,
                test=test,
                dist=dist,
            )
            run.log(step, {f"eval/{k}": v for k, v in last_eval.items()})
            if dist.is_main:
                run.bar.write(f"[sft] step {step}: " + console_summary(last_eval, cfg.eval.cfg_weight))
        run.step_done(step, every=cfg.run.checkpoint_every, total=optim.steps, checkpoint=checkpoint)
    run.finish(summary={f"final/{k}": v for k, v in last_eval.items()})
    # DDP's reducer holds the process group: dropped only when main() returned, it destroyed the gloo group there,
    # joining gloo threads that waited for the GIL (a rank hung at exit). Released first, the group is destroyed
    # in shutdown, after its barrier (dial_trl.runtime.distributed.shutdown).
    del train_loss
    shutdown(dist)
    if not dist.is_main:
        return run.last_path
    print(f"[sft] final metrics: {last_eval}")
    print(f"[sft] run directory {run.run_dir.resolve()}; W&B offline files under {run.run_dir.resolve() / 'wandb'}")
    print(f"[sft] final checkpoint: {run.last_path.resolve()}")
    print(f"[sft] policy for from_pretrained: {export_pretrained(run.last_path).resolve()}")
    return run.last_path


if __name__ == "__main__":
    from dial_trl.runtime.cli import run_cli

    run_cli(main, "sft")
