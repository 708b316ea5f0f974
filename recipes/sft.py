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
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict

from dial_trl import keys
from dial_trl.data import Benchmark, intent_weights
from dial_trl.evaluation.adherence import console_summary
from dial_trl.evaluation.rfs_eval import evaluate_on_pool
from dial_trl.intents import ambiguous_labels
from dial_trl.objectives.flow_matching import FlowMatchingLoss
from dial_trl.policy.normalizer import fit_normalizer
from dial_trl.runtime.checkpoint import rng_state, set_rng_state
from dial_trl.runtime.config import config_dict, parse_config
from dial_trl.runtime.datasets import ensure_benchmark
from dial_trl.runtime.distributed import Distributed, init_distributed, shutdown
from dial_trl.runtime.policy_io import export_pretrained, load_policy_state, make_policy
from dial_trl.runtime.run_loop import TrainingRun
from dial_trl.runtime.schedule import warmup_cosine
from dial_trl.runtime.sharding import global_slice
from dial_trl.splits import pool_split_masks

# The recipes run from a checkout (not installed with dial_trl): its root makes `recipes.<name>` importable.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from recipes.configuration_sft import PRESETS_DIR, RESUME_OVERRIDABLE, SFTConfig  # noqa: E402

__all__ = ["PRESETS_DIR", "RESUME_OVERRIDABLE", "SFTConfig", "draw_batch", "main", "make_optimizer", "training_frames"]


def training_frames(cfg: SFTConfig, bench: Benchmark) -> tuple[TensorDict, torch.Tensor | None]:
    """The frames SFT trains on (the build's training frames, plus its counterfactual demonstrations when asked
    for, with ambiguous intent labels marked for the NULL branch) and their sampling weights (None: uniform)."""
    train = bench.train.frames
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
    return train, intent_weights(train[keys.INTENT].reshape(-1), cfg.data.intent_balance)


def draw_batch(train: TensorDict, weights: torch.Tensor | None, size: int, generator: torch.Generator) -> TensorDict:
    """One batch of ``size`` frames. Drawn here, not by a torch sampler: RandomSampler draws its indices 32 at a
    time from the generator (another sequence than one randint per batch, so every committed run's batches would
    change), and under torchrun every rank draws the *global* batch and keeps its slice (runtime/distributed.py),
    which DistributedSampler's sharding does not give. WeightedRandomSampler is this multinomial draw."""
    if weights is None:
        idx = torch.randint(0, train.batch_size[0], (size,), generator=generator)
    else:
        idx = torch.multinomial(weights, size, replacement=True, generator=generator)
    return train[idx]


def make_optimizer(cfg: SFTConfig, policy: torch.nn.Module) -> tuple[torch.optim.Optimizer, Any]:
    """AdamW with warm-up and cosine decay (DIAL §4.1; the settings in ``cfg.optim``)."""
    optim = cfg.optim
    optimizer = torch.optim.AdamW(
        policy.parameters(), lr=optim.lr, betas=optim.betas, eps=optim.eps, weight_decay=optim.weight_decay
    )
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda s: warmup_cosine(s, optim.warmup_steps, optim.steps)
    )
    return optimizer, scheduler


def make_model(
    cfg: SFTConfig, train: TensorDict, run: TrainingRun, dist: Distributed
) -> tuple[torch.nn.Module, FlowMatchingLoss, torch.nn.Module, dict[str, Any]]:
    """(policy, its flow-matching loss, the loss as trained: DDP-wrapped under torchrun, the model config saved in
    checkpoints). The normaliser holds the statistics of the frames it trains on."""
    model_config = {**dataclasses.asdict(cfg.model), "image_keys": list(cfg.data.image_keys)}
    model_config["image_encoder"] = model_config.pop("encoder")  # dial_trl.policy.encoders.ImageEncoderSpec
    with run.validating():  # a model too large for this machine is one line, before anything is written
        policy = make_policy(model_config, fit_normalizer(train))
    policy.set_precision(cfg.precision).set_kernels(cfg.kernels)
    loss_fn = FlowMatchingLoss(policy, **dataclasses.asdict(cfg.loss))
    policy.to(dist.device)
    train_loss: torch.nn.Module = loss_fn
    if dist.enabled:  # DDP over the loss module: its forward runs the policy, its backward all-reduces gradients
        from torch.nn.parallel import DistributedDataParallel

        train_loss = DistributedDataParallel(loss_fn)
    return policy, loss_fn, train_loss, model_config


def update(
    train_loss: torch.nn.Module,
    batch: TensorDict,
    policy: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    grad_clip: float,
    run: TrainingRun,
    at: int,
) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
    """One optimizer step on ``batch``: (the losses, reduced across ranks, and the clipped gradient's norm). A
    non-finite loss or gradient stops the run with its last checkpoint intact (``run.nan_stop``)."""
    out = train_loss(batch)
    loss = out["loss_flow"] + out["loss_intent"]
    if run.dist.enabled:
        reduced = run.dist.mean({k: out[k].detach() for k in out.keys()})
        out = {k: torch.tensor(v) for k, v in reduced.items()}
    if not torch.isfinite(out["loss_flow"] + out["loss_intent"]):
        run.nan_stop("non-finite loss", at, f" (flow {out['loss_flow'].item()}, intent {out['loss_intent'].item()})")
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    grad_norm = torch.nn.utils.clip_grad_norm_(policy.parameters(), grad_clip)
    run.check_finite(at, **{"gradient norm": grad_norm})
    optimizer.step()
    return out, grad_norm


def evaluate(
    cfg: SFTConfig,
    policy: torch.nn.Module,
    pool: TensorDict,
    held: torch.Tensor,
    test: torch.Tensor | None,
    dist: Distributed,
) -> dict[str, float]:
    """The deployed decode's standard RFS (and adherence) on the held-out pool, and on the test split where the
    build has one; sharded over the ranks (each decodes its share of the frames)."""
    return evaluate_on_pool(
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


def data_identity(cfg: SFTConfig, bench: Benchmark) -> dict[str, Any]:
    """What a checkpoint records beside its state: its role (ordinary or intent SFT) and the data it trained on."""
    return {
        "unconditional": cfg.loss.unconditional,
        "dataset": str(cfg.data.dataset),
        "dataset_preset": cfg.data.dataset_preset,
        "dataset_hash": bench.meta.get("content_hash"),
    }


def step_metrics(out: Mapping[str, torch.Tensor], grad_norm: torch.Tensor, lr: float) -> dict[str, Any]:
    return {
        "losses/flow": out["loss_flow"],
        "losses/intent": out["loss_intent"],
        "train/intent_accuracy": out["intent_accuracy"],
        "train/grad_norm": grad_norm,
        "train/cfg_drop_fraction": out["cfg_drop_fraction"],
        "charts/lr": lr,
    }


def open_run(argv: list[str] | None) -> tuple[SFTConfig, Distributed, Any, TrainingRun]:
    """The config from the command line, the process group (torchrun) with this rank's share of the batch, and the
    run directory (resumed with its checkpoint checked against the config)."""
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
    return cfg, dist, shard, run


def restore(
    run: TrainingRun,
    policy: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    scheduler: Any,
    batches: torch.Generator,
) -> tuple[int, dict[str, float]]:
    """A resumed run's weights, optimizer, schedule and batch stream from its checkpoint: (its step, its last
    evaluation); (0, {}) for a fresh start."""
    payload = run.payload
    if payload is None:
        return 0, {}
    with run.validating():
        load_policy_state(policy, payload["model"], run.last_path)
    optimizer.load_state_dict(payload["optimizer"])
    scheduler.load_state_dict(payload["scheduler"])
    set_rng_state(payload["rng"], {"batches": batches})
    return payload["step"], payload.get("metrics", {})


def main(argv: list[str] | None = None) -> Path:
    cfg, dist, shard, run = open_run(argv)
    payload = run.payload
    with run.validating():  # everything is validated before anything in the run directory is rewritten
        bench = ensure_benchmark(
            cfg.data.dataset,
            cfg.data.dataset_preset,
            cfg.data.image_keys,
            build_missing=payload is None,
            expect_hash=payload.get("dataset_hash") if payload else None,
        )
    pool, split = bench.pool.frames, pool_split_masks(bench)
    held, test = split["held_out"], (split["test"] if split["test"].any() else None)  # test: builds that have one
    train, weights = training_frames(cfg, bench)

    # Model, loss, optimizer (DIAL §3.1).
    policy, loss_fn, train_loss, model_config = make_model(cfg, train, run, dist)
    optim = cfg.optim
    optimizer, scheduler = make_optimizer(cfg, policy)
    batches = torch.Generator().manual_seed(cfg.seed)
    step, last_eval = restore(run, policy, optimizer, scheduler, batches)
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
                **data_identity(cfg, bench),
            },
            at=at,
            finite={"model": policy.state_dict(), "optimizer": optimizer.state_dict()},
        )

    while step < optim.steps:
        batch = draw_batch(train, weights, optim.batch_size, batches)
        if dist.enabled:  # every rank draws the global batch's randomness, keeps its slice (runtime/distributed.py)
            batch = global_slice(batch, loss_fn, shard, dist.world_size)
        out, grad_norm = update(train_loss, batch.to(dist.device), policy, optimizer, optim.grad_clip, run, step + 1)
        scheduler.step()
        step += 1
        run.bar.update(1)
        if step % cfg.run.log_every == 0:
            run.log(step, step_metrics(out, grad_norm, scheduler.get_last_lr()[0]))
            run.bar.set_postfix(flow=f"{out['loss_flow'].item():.3f}", intent=f"{out['loss_intent'].item():.3f}")
        if step % cfg.eval.every == 0 or step == optim.steps:
            last_eval = evaluate(cfg, policy, pool, held, test, dist)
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
    if dist.is_main:
        print(f"[sft] final metrics: {last_eval}")
        print(f"[sft] run directory {run.run_dir.resolve()}; W&B offline files under {run.run_dir.resolve() / 'wandb'}")
        print(f"[sft] final checkpoint: {run.last_path.resolve()}")
        print(f"[sft] policy for from_pretrained: {export_pretrained(run.last_path).resolve()}")
    return run.last_path


if __name__ == "__main__":
    from dial_trl.runtime.cli import run_cli

    run_cli(main, "sft")
