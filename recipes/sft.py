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

from dial_trl.runtime.threads import set_wait_policy  # isort: skip

set_wait_policy()  # before torch loads: OpenMP reads its wait policy once (dial_trl/runtime/threads.py)

import dataclasses
from pathlib import Path
from typing import Any, ClassVar

import torch
from tensordict import TensorDict

from dial_trl import keys
from dial_trl.data import intent_weights
from dial_trl.evaluation.adherence import ADHERENCE_WEIGHTS, console_summary
from dial_trl.evaluation.rfs_eval import evaluate_on_pool
from dial_trl.intents import ambiguous_labels
from dial_trl.objectives.flow_matching import DEFAULT_P_DROP, DEFAULT_P_SCENE_DROP, FlowMatchingLoss
from dial_trl.policy.encoders import ENCODER_MODES, LORA_TARGETS, ImageEncoderSpec
from dial_trl.policy.guidance import ADAPTIVE_SLOPE, DEPLOYMENT_WEIGHT
from dial_trl.policy.model import CONDITIONINGS, KERNELS, KERNELS_HELP, RECIPE_CONDITIONING
from dial_trl.policy.normalizer import fit_normalizer
from dial_trl.precision import PRECISIONS
from dial_trl.runtime.checkpoint import rng_state, set_rng_state
from dial_trl.runtime.config import RUN_OPTION_FIELDS, RunConfig, config_dict, group, option, parse_config
from dial_trl.runtime.datasets import ensure_benchmark
from dial_trl.runtime.distributed import init_distributed, shutdown
from dial_trl.runtime.policy_io import load_policy_state, make_policy
from dial_trl.runtime.run_loop import TrainingRun
from dial_trl.runtime.schedule import warmup_cosine
from dial_trl.splits import pool_held_out

#: Settings a resume may change (with --run.resume_override NAME): they do not alter what the steps compute, except
#: ``optim.steps``, which moves the end of the cosine schedule (the LR from the resume point on follows the new
#: horizon).
#: data.dataset: a moved dataset (its content hash is verified against the checkpoint's on every resume)
RESUME_OVERRIDABLE = ("optim.steps", "eval.every", "data.dataset", *RUN_OPTION_FIELDS)
PRESETS_DIR = Path(__file__).resolve().parent / "configs" / "sft"


@dataclasses.dataclass
class DataConfig:
    dataset: str = option("datasets/highway_e2e", "benchmark directory (built on first use when missing)")
    dataset_preset: str = option("default", "benchmark preset to build when the dataset is missing")
    image_keys: tuple[str, ...] = option((keys.BEV,), "image features the scene encoder reads")
    counterfactual: bool = option(
        True,
        "also train on the build's counterfactual demonstrations when it has them (a *-cf benchmark preset; "
        "never for the ordinary-SFT baseline, which imitates the logged driver only)",
    )
    intent_balance: float = option(
        0.0,
        "sample training frames with weight (intent frequency)^-b: 0 = as logged, 1 = every intent equally often",
        ge=0.0,
        le=1.0,
    )
    label_margin: float = option(
        0.0,
        "train frames whose intent label lies within this relative margin of a labeller threshold on the NULL "
        "branch only (dial_trl.intents.ambiguous_labels; 0 = off; not in DIAL)",
        ge=0.0,
        le=0.9,
    )

    def check(self) -> list[str]:
        return [] if self.image_keys else ["--data.image_keys needs at least one image feature"]


@dataclasses.dataclass
class EncoderConfig:
    """Every camera's image encoder (dial_trl/policy/encoders.py); DIAL's backbone is a pretrained VLA (DIAL §4.1)."""

    backend: str = option(
        "tiny_cnn",
        "'tiny_cnn' (a small CNN trained from scratch: the embedded benchmark's), 'torchvision:<name>' (e.g. "
        "torchvision:resnet18), 'timm:<name>' or 'hf:<model type>' (e.g. hf:dinov2, hf:siglip_vision_model; the "
        "last two need the [vision] extra): a backbone's feature map or patch tokens as tokens",
    )
    weights: str = option(
        "",
        "local backbone weights, nothing is downloaded: a state-dict file (torchvision, timm) or a save_pretrained "
        "directory (hf); empty: random init",
    )
    mode: str = option(
        "trainable",
        "'trainable', 'frozen' (backbone fixed, in eval mode; projection and positions learn), 'last_k' or "
        "'lora' (timm, hf: low-rank adapters only)",
        choices=ENCODER_MODES,
    )
    last_k: int = option(1, "backbone stages or blocks left trainable under --model.encoder.mode last_k", ge=1)
    grid: int = option(4, "tokens per image: grid x grid", ge=1)
    config: dict[str, Any] = option(
        {}, "backbone config overrides, a mapping (timm: create_model arguments; hf: config fields), e.g. '{depth: 2}'"
    )
    lora_rank: int = option(8, "LoRA rank under --model.encoder.mode lora", ge=1)
    lora_targets: str = option(LORA_TARGETS, "comma-separated names of the linear layers LoRA adapts")
    grad_checkpointing: bool = option(False, "recompute a trainable timm or hf backbone's activations in backward")

    def check(self) -> list[str]:
        try:
            ImageEncoderSpec(**dataclasses.asdict(self))
        except ValueError as err:
            return [f"--model.encoder: {err}"]
        return []


@dataclasses.dataclass
class ModelConfig:
    """Sized for 2 CPU cores; DIAL's backbone is a multi-billion-parameter VLA (DIAL §4.1)."""

    dim: int = option(128, "token width", ge=1)
    encoder_depth: int = option(2, "prefix transformer layers", ge=1)
    head_depth: int = option(3, "suffix (flow head) transformer layers", ge=1)
    heads: int = option(4, "attention heads", ge=1)
    conditioning: str = option(
        RECIPE_CONDITIONING,
        "how the flow head takes time + intent: 'adaln' modulates every suffix block (adaLN-Zero, as DiT and "
        "pi0.5's action expert), 'additive' adds it to the action tokens once, 'adaln_token' adds a separate intent "
        "token (not in DIAL; adaln steers best, reports/notes/2026-12-17-intents-that-steer.md)",
        choices=CONDITIONINGS,
    )
    encoder: EncoderConfig = group(EncoderConfig, "the image encoder of every camera")

    def check(self) -> list[str]:
        return (
            [f"--model.dim {self.dim} must be divisible by --model.heads {self.heads}"] if self.dim % self.heads else []
        )


@dataclasses.dataclass
class LossConfig:
    """Intent-conditioned flow matching with CFG dropout plus the intent classifier (DIAL §3.1)."""

    unconditional: bool = option(False, "ordinary SFT baseline: never condition on intents (DIAL §4.2)")
    p_drop: float = option(
        DEFAULT_P_DROP,
        "CFG dropout of the intent to NULL; DIAL gives none, 0.1 is common practice (Ho & Salimans 2022)",
        ge=0.0,
        le=1.0,
    )
    p_scene_drop: float = option(
        DEFAULT_P_SCENE_DROP,
        "share of frames that keep their intent but train the flow head on a zero prefix (no scene), so the intent "
        "alone must carry the maneuver (0 = off; not in DIAL; more diversity at equal RFS, "
        "reports/notes/2026-12-17-intents-that-steer.md)",
        ge=0.0,
        le=1.0,
    )
    intent_coef: float = option(0.5, "weight of the intent classifier's cross-entropy", ge=0.0)
    classifier_trains_encoder: bool = option(
        False,
        "whether the intent classifier's cross-entropy also trains the shared scene encoder (true: DIAL §3.1's "
        "joint training); false reads a detached prefix (not in DIAL; more adherence and RFS, "
        "reports/notes/2026-12-17-intents-that-steer.md)",
    )
    time_alpha: float = option(1.5, "pi0 time distribution Beta(alpha, beta)", gt=0.0)
    time_beta: float = option(1.0, "pi0 time distribution Beta(alpha, beta)", gt=0.0)
    time_min: float = option(0.001, "smallest sampled flow time (pi0: 0.001; keeps the target finite)", ge=0.0, le=1.0)


@dataclasses.dataclass
class OptimConfig:
    steps: int = option(
        2000,
        "optimizer steps (reduced for 2 cores; adherence falls with longer training, "
        "reports/notes/2026-12-17-intents-that-steer.md)",
        ge=1,
    )
    batch_size: int = option(64, "frames per step", ge=1)
    lr: float = option(5e-4, "AdamW peak learning rate", gt=0.0)
    betas: tuple[float, float] = option((0.9, 0.999), "AdamW betas (torch defaults)", ge=0.0, le=1.0)
    eps: float = option(1e-8, "AdamW epsilon (torch default)", gt=0.0)
    weight_decay: float = option(1e-4, "AdamW weight decay", ge=0.0)
    warmup_steps: int = option(200, "linear warm-up steps before cosine decay", ge=0)
    grad_clip: float = option(1.0, "gradient-norm clip", gt=0.0)


@dataclasses.dataclass
class EvalConfig:
    """Standard RFS of the deployment decode on the pool (DIAL §4.1)."""

    every: int = option(1000, "evaluate every N steps (and at the end)", ge=1)
    cfg_weight: float = option(
        DEPLOYMENT_WEIGHT, "CFG weight w of the deployment decode (not in DIAL: it states none)", ge=0.0
    )
    num_steps: int = option(10, "ODE denoising steps (DIAL / flow-sampling spec: 10)", ge=1)
    adherence_weights: tuple[float, ...] = option(
        ADHERENCE_WEIGHTS,
        "CFG weights at which intent adherence is measured on the held-out frames (empty: off; intent models only)",
        ge=0.0,
    )
    adherence_slopes: tuple[float, ...] = option(
        (ADAPTIVE_SLOPE,),
        "slopes a of the intent-adaptive CFG weight w + a*(max_j p_j - p_c) (dial_trl.policy.guidance) at which "
        "adherence is also measured, at the deployment weight (empty: off; not in DIAL; "
        "reports/notes/2026-12-17-intents-that-steer.md)",
        ge=0.0,
    )


@dataclasses.dataclass
class SFTConfig:
    preset: str = option("default", "the preset these values started from (recorded; set it with --preset)")
    seed: int = option(0, "seed of weights, batches, noise and CFG dropout")
    precision: str = option(
        "fp32",
        "network matmuls: fp32, or bf16 under autocast with every log-prob, ratio, loss and the RFS in fp32 "
        "(dial_trl/precision.py); pays off on GPUs, slower on CPUs without bf16 units (~7x on the 2-core AMD EPYC)",
        choices=PRECISIONS,
    )
    kernels: str = option("exact", KERNELS_HELP, choices=KERNELS)
    run: RunConfig = group(RunConfig)
    data: DataConfig = group(DataConfig)
    model: ModelConfig = group(ModelConfig)
    loss: LossConfig = group(LossConfig)
    optim: OptimConfig = group(OptimConfig)
    eval: EvalConfig = group(EvalConfig)

    #: What a saved config without these fields trained with (dial_trl.runtime.config.saved_config): each was added with
    #: the earlier behaviour as its default, and the recipe default changed later (model.conditioning: adaLN; the
    #: detached classifier and scene dropout 0.1 — CHANGELOG.md, 2026-12-14 and 2026-12-18).
    LEGACY_DEFAULTS: ClassVar[dict[str, Any]] = {
        "model.conditioning": "additive",
        "loss.classifier_trains_encoder": True,
        "loss.p_scene_drop": 0.0,
    }


def global_slice(batch: TensorDict, loss_fn: FlowMatchingLoss, shard: slice, world_size: int) -> TensorDict:
    """This rank's slice of the global ``batch``, with the global batch's flow randomness (drawn here exactly as
    one process would draw it) and the intent loss's denominator (logged frames over all ranks / world size),
    so that averaging the ranks' gradients gives the single-process gradient."""
    n = batch.batch_size[0]
    t, noise, drop_u = loss_fn.draw_randomness(n)
    logged = ~batch[keys.COUNTERFACTUAL].reshape(n).bool()
    part = batch[shard].clone(False)
    part.set(keys.FLOW_TIME, t[shard])
    part.set(keys.FLOW_NOISE, noise[shard])
    if drop_u is not None:
        part.set(keys.FLOW_DROP_UNIFORM, drop_u[shard])
    denominator = logged.sum().clamp(min=1).float() / world_size
    part.set(keys.FLOW_INTENT_DENOMINATOR, denominator.expand(part.batch_size[0]).clone())
    return part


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
    train, pool, held = bench.train.frames, bench.pool.frames, pool_held_out(bench)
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
    return run.last_path


if __name__ == "__main__":
    from dial_trl.runtime.cli import run_cli

    run_cli(main, "sft")
