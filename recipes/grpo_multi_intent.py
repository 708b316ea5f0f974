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

from dial_trl.runtime.threads import set_wait_policy  # isort: skip

set_wait_policy()  # before torch loads: OpenMP reads its wait policy once (dial_trl/runtime/threads.py)

import dataclasses
import sys
from pathlib import Path

import torch
from tensordict import TensorDictBase
from torchrl._utils import timeit
from tqdm import tqdm

from dial_trl import keys
from dial_trl.collectors.multi_intent import STRATEGIES, MultiIntentCollector, intent_layout
from dial_trl.data import DatasetError
from dial_trl.envs.scene_bandit import SceneBanditEnv
from dial_trl.evaluation.adherence import console_summary
from dial_trl.evaluation.rfs_eval import evaluate_on_pool
from dial_trl.objectives.grpo import ADVANTAGE_EPS, CLIP_EPSILON, KL_COEF, MultiIntentGRPOLoss
from dial_trl.policy.actor import IntentFlowActor, check_replay
from dial_trl.policy.guidance import DEPLOYMENT_WEIGHT
from dial_trl.policy.model import KERNELS, KERNELS_HELP
from dial_trl.policy.samplers import noise_window
from dial_trl.precision import PRECISIONS
from dial_trl.rewards.rfs import REWARD_VARIANTS, make_reward_fn
from dial_trl.runtime.checkpoint import CheckpointError, rng_state, set_rng_state
from dial_trl.runtime.config import RUN_OPTION_FIELDS, RunConfig, config_dict, group, option, parse_config
from dial_trl.runtime.datasets import ensure_benchmark, sft_dataset
from dial_trl.runtime.distributed import Distributed, init_distributed, shutdown
from dial_trl.runtime.policy_io import load_policy_state, policy_from_checkpoint
from dial_trl.runtime.run_dir import CHECKPOINT_DIR
from dial_trl.runtime.run_loop import TrainingRun
from dial_trl.splits import rl_split

#: Settings a resume may change (with --run.resume_override NAME): none alters what an iteration computes (the LR
#: is constant, so the total number of iterations only moves the end).
#: init.*: a moved SFT checkpoint or dataset (the data's content hash is verified against the run's own on resume;
#: the weights and the frozen reference come from the run's checkpoint)
RESUME_OVERRIDABLE = ("optim.iterations", "eval.every", "init.sft_checkpoint", "init.dataset", *RUN_OPTION_FIELDS)
PRESETS_DIR = Path(__file__).resolve().parent / "configs" / "grpo"


@dataclasses.dataclass
class GRPORunConfig(RunConfig):
    log_every: int = option(1, "log training metrics every N iterations", ge=1)
    checkpoint_every: int = option(20, "checkpoint every N iterations (and at the end, and on Ctrl-C)", ge=1)


@dataclasses.dataclass
class InitConfig:
    sft_checkpoint: str = option(
        "runs/sft/default/checkpoints/last.pt", "SFT checkpoint to start from (and the frozen reference)"
    )
    dataset: str = option("", "benchmark directory (default: the one the SFT run trained on)")


@dataclasses.dataclass
class GroupsConfig:
    """How the K samples of a scene group are assigned intents (DIAL §3.2, §4.4)."""

    strategy: str = option(
        "multi",
        "intent assignment per group (DIAL §4.4); 'none': every sample NULL, the plain Flow-GRPO control",
        choices=STRATEGIES,
    )
    num_intents: int = option(
        8, "C, intents per group for 'multi' (DIAL §3.2: 8); single-intent strategies draw from the first C", ge=1, le=8
    )
    group_size: int = option(
        16,
        "K samples per scene group: S = K / C for 'multi' (DIAL main: C = 8, S = 2), "
        "S = K for single-intent strategies (DIAL §4.4, same K)",
        ge=1,
    )
    scenes_per_batch: int = option(4, "scene groups per iteration (DIAL §4.1: batch size 4)", ge=1)

    def layout(self) -> tuple[int, int]:
        """(C, S) of this strategy."""
        c = self.num_intents if self.strategy == "multi" else 1
        return intent_layout(self.strategy, self.num_intents, self.group_size // c)

    def check(self) -> list[str]:
        if self.strategy == "multi" and self.group_size % self.num_intents:
            return [
                f"--groups.group_size {self.group_size} must be a multiple of --groups.num_intents "
                f"{self.num_intents} for 'multi' (S = K / C samples per intent)"
            ]
        return []


@dataclasses.dataclass
class SamplerConfig:
    """The stochastic rollout sampler whose path log-probability GRPO optimises (DIAL §3.3)."""

    kind: str = option("cps", "stochastic sampler for rollouts (DIAL §4.1: CPS)", choices=("cps", "sde"))
    noise_level: float = option(0.5, "CPS eta (DIAL §4.1: 0.5)", gt=0.0)
    num_steps: int = option(10, "denoising steps", ge=1)
    cfg_weight: float = option(
        1.0,
        "CFG weight w of the rollouts: guided velocity v_null + w (v_c - v_null); the stored and replayed path "
        "log-probs are those of the guided chain (DIAL §4.1 'multi-intent CFG GRPO'); 1: no guidance. Default 1 "
        "from a measured sweep: w = 1 / 1.5 / 2 reached held-out RFS 8.140 / 8.087 / 8.122 after 60 iterations "
        "(one seed, within noise; reports/README.md)",
        ge=0.0,
    )
    cfg_slope: float = option(
        0.0,
        "slope a of the intent-adaptive rollout weight w + a*(max_j p_j - p_c) (dial_trl.policy.guidance): intents "
        "the classifier finds unlikely on a scene are guided harder; each sample's weight is stored for replay. 0: "
        "the fixed weight w (not in DIAL; a > 0 keeps diversity but costs RFS, "
        "reports/notes/2026-12-17-intents-that-steer.md)",
        ge=0.0,
    )
    window: int = option(
        0,
        "W: denoising steps that draw noise; the others are ODE steps and the path log-prob, the ratio, the k3 KL "
        "and the replay cover the window only (about W/N of the replay cost; dial_trl.policy.samplers). 0: every "
        "step (DIAL §3.4)",
        ge=0,
    )
    window_start: int = option(0, "the window's first step (0: from t = 1, the noisiest)", ge=0)
    window_random: bool = option(
        False, "draw the window's position anew for every batch instead of window_start (a sliding window)"
    )

    def check(self) -> list[str]:
        if not self.window:
            return []
        try:
            noise_window(self.kind, self.num_steps, self.window, 0 if self.window_random else self.window_start)
        except ValueError as err:
            return [f"--sampler.window {self.window}: {err}"]
        return []


@dataclasses.dataclass
class RewardConfig:
    variant: str = option("main", "training reward (DIAL Table 4)", choices=tuple(REWARD_VARIANTS))
    floor: bool = option(True, "apply the floor of 4 outside every trust region to the shaped reward")


@dataclasses.dataclass
class GRPOLossConfig:
    """The clipped path-ratio objective with a k3 KL to the frozen SFT reference (DIAL §3.4)."""

    clip_epsilon: float = option(CLIP_EPSILON, "PPO clip on the path ratio (DIAL §4.1: 0.2)", gt=0.0)
    kl_coef: float = option(KL_COEF, "beta of the k3 path-KL to the SFT reference (DIAL §4.1: 0.002)", ge=0.0)
    advantage_eps: float = option(ADVANTAGE_EPS, "added to the group's reward std before dividing (DIAL §3.4)", gt=0.0)
    kl_delta_clamp: float = option(20.0, "clamp of log(pi_ref / pi) inside the k3 term (numerical guard)", gt=0.0)


@dataclasses.dataclass
class GRPOOptimConfig:
    iterations: int = option(200, "GRPO iterations (collect + update); ~5 min on 2 cores", ge=1)
    lr: float = option(
        1e-5,
        "constant Adam learning rate; DIAL's 5e-7 is for a billion-parameter VLA, this one is "
        "sized for this 1.4 M-parameter head (clip fraction stays moderate)",
        gt=0.0,
    )
    betas: tuple[float, float] = option((0.9, 0.999), "Adam betas (torch defaults)", ge=0.0, le=1.0)
    eps: float = option(1e-8, "Adam epsilon (torch default)", gt=0.0)
    weight_decay: float = option(0.0, "Adam (L2) weight decay", ge=0.0)
    update_epochs: int = option(1, "passes over each collected batch", ge=1)
    minibatches: int = option(2, "minibatches per pass (groups are never split: at most one per scene group)", ge=1)
    grad_clip: float = option(1.0, "gradient-norm clip", gt=0.0)


@dataclasses.dataclass
class GRPOEvalConfig:
    """Standard RFS of the deployment decode on the pool; the best held-out checkpoint is selected (DIAL §4.2)."""

    every: int = option(20, "evaluate every N iterations (and at 0 and the end)", ge=1)
    cfg_weight: float = option(
        DEPLOYMENT_WEIGHT, "CFG weight of the deployment decode at evaluation (not in DIAL)", ge=0.0
    )
    num_steps: int = option(10, "ODE denoising steps of the deployment decode", ge=1)
    adherence_weights: tuple[float, ...] = option(
        (DEPLOYMENT_WEIGHT,),
        "CFG weights at which intent adherence is measured on the held-out frames at every evaluation (empty: "
        "off); default the deployment weight only: the sweep over 1, 1.5, 2, 3 cost more than the rest of an "
        "evaluation (reports/perf.md), and recipes/report.py measures it on every final checkpoint",
        ge=0.0,
    )
    adherence_slopes: tuple[float, ...] = option(
        (),
        "slopes a of the intent-adaptive CFG weight w + a*(max_j p_j - p_c) (dial_trl.policy.guidance) at which "
        "adherence is also measured at every evaluation, at the deployment weight (default: off; recipes/report.py "
        "measures it on every final checkpoint)",
        ge=0.0,
    )


@dataclasses.dataclass
class GRPOConfig:
    preset: str = option("default", "the preset these values started from (recorded; set it with --preset)")
    seed: int = option(0, "seed of scene order, sampling noise and the random strategy")
    precision: str = option(
        "fp32",
        "network matmuls: fp32, or bf16 under autocast with every log-prob, ratio, loss and the RFS in fp32 "
        "(dial_trl/precision.py); pays off on GPUs, slower on CPUs without bf16 units (~7x on the 2-core AMD EPYC)",
        choices=PRECISIONS,
    )
    kernels: str = option("exact", KERNELS_HELP, choices=KERNELS)
    run: GRPORunConfig = group(GRPORunConfig)
    init: InitConfig = group(InitConfig)
    groups: GroupsConfig = group(GroupsConfig)
    sampler: SamplerConfig = group(SamplerConfig)
    reward: RewardConfig = group(RewardConfig)
    loss: GRPOLossConfig = group(GRPOLossConfig)
    optim: GRPOOptimConfig = group(GRPOOptimConfig)
    eval: GRPOEvalConfig = group(GRPOEvalConfig)


def minibatch_loss(
    loss_fn: MultiIntentGRPOLoss, batch: TensorDictBase, groups: torch.Tensor, dist: Distributed
) -> tuple[dict[str, torch.Tensor], torch.Tensor | None]:
    """The GRPO loss of the minibatch of scene groups ``groups`` (indices into the global batch) → (its outputs,
    the loss to backpropagate, or None when this rank holds none of its groups).

    One process: ``loss_fn(batch[groups])``. Under torchrun this rank holds groups r·g … (r + 1)·g − 1 of the
    global batch (``g`` its own count); it computes the loss on those in the minibatch and weights it by their
    share of the minibatch, so that summing the ranks' gradients (:meth:`Distributed.sum_gradients`) gives the
    one-process gradient of the mean over all its samples. The outputs are the same weighted sums; ``ratio_std``
    and ``ess`` are rebuilt from the global first and second moments of the ratio (population std, as the loss).
    """
    if not dist.enabled:
        out = loss_fn(batch[groups])
        return {k: v.detach() for k, v in out.items()}, out["loss_objective"] + out["loss_kl_ref"]
    g = batch.batch_size[0]
    mine = groups[(groups >= dist.rank * g) & (groups < (dist.rank + 1) * g)] - dist.rank * g
    share = mine.numel() / groups.numel()
    loss, local = None, dict.fromkeys([*loss_fn.out_keys, "ratio_sq_mean"], 0.0)
    if mine.numel():
        out = loss_fn(batch[mine.to(batch.device)])
        loss = (out["loss_objective"] + out["loss_kl_ref"]) * share
        local = {k: float(out[k].detach()) * share for k in loss_fn.out_keys}
        local["ratio_sq_mean"] = (float(out["ratio_std"]) ** 2 + float(out["ratio_mean"]) ** 2) * share  # E[r^2]
    total = dist.sum(local)
    mean, sq = total["ratio_mean"], total.pop("ratio_sq_mean")
    total["ratio_std"] = max(sq - mean**2, 0.0) ** 0.5
    total["ess"] = min(mean**2 / sq, 1.0) if sq > 0 else 0.0  # (sum r)^2 / (n sum r^2)
    return {k: torch.tensor(v) for k, v in total.items()}, loss


def main(argv: list[str] | None = None) -> Path:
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
    payload, best_path = run.payload, run.run_dir / CHECKPOINT_DIR / "best.pt"
    with run.validating():  # everything is validated before anything in the run directory is rewritten
        policy, sft = policy_from_checkpoint(cfg.init.sft_checkpoint)
        if sft.get("kind") != "sft":
            raise CheckpointError(
                f"{cfg.init.sft_checkpoint} is a {sft.get('kind', 'unknown')!r} checkpoint, not an "
                "SFT one: pass the runs/sft/<name>/checkpoints/last.pt of a recipes/sft.py run"
            )
        if cfg.init.dataset:
            bench = ensure_benchmark(
                cfg.init.dataset,
                image_keys=tuple(policy.image_keys),
                build_missing=False,
                expect_hash=payload.get("dataset_hash") if payload else None,
            )
        else:  # the SFT run's own data, verified by content hash, never rebuilt silently
            dataset, dataset_preset = sft_dataset(sft)
            own = payload.get("dataset_hash") if payload else None  # a resume continues on its own data
            if own is not None and sft.get("dataset_hash") not in (None, own):
                raise DatasetError(
                    f"this run trained on data {own}, but its SFT checkpoint {cfg.init.sft_checkpoint} now records "
                    f"data {sft['dataset_hash']} (retrained since?): resume from the SFT checkpoint the run started "
                    "from, or start a new run"
                )
            bench = ensure_benchmark(
                dataset,
                dataset_preset,
                tuple(policy.image_keys),
                expect_hash=own or sft.get("dataset_hash"),
                build_missing=False,
            )
    unconditional = bool(sft.get("unconditional"))
    if unconditional and cfg.groups.strategy != "none" and dist.is_main:
        print(
            "[grpo] warning: the SFT checkpoint was trained without intents (ordinary-SFT baseline); the plain "
            "Flow-GRPO control on it is --groups.strategy none"
        )
    with run.validating():
        pool, held = bench.pool.frames, rl_split(bench)  # scenes on both sides of the split

    # Env over the RL-train scenes, actor, loss (reference = the SFT weights, frozen), collector, optimizer.
    c, s = cfg.groups.layout()
    env = SceneBanditEnv(
        pool[~held],
        cfg.groups.scenes_per_batch,
        c * s,
        make_reward_fn(cfg.reward.variant, cfg.reward.floor),
        image_keys=tuple(policy.image_keys),
        seed=cfg.seed,
        device=dist.device,
        rank=dist.rank,
        world_size=dist.world_size,
    )
    policy.to(dist.device).set_precision(cfg.precision).set_kernels(cfg.kernels)
    sampler = cfg.sampler
    actor = IntentFlowActor(
        policy,
        sampler.kind,
        noise_level=sampler.noise_level,
        num_steps=sampler.num_steps,
        cfg_weight=sampler.cfg_weight,
        cfg_slope=sampler.cfg_slope,
        share_prefix=True,
        noise_window=sampler.window or None,
        noise_window_start="random" if sampler.window_random else sampler.window_start,
    )
    loss_fn = MultiIntentGRPOLoss(actor, **dataclasses.asdict(cfg.loss))
    collector = MultiIntentCollector(
        env,
        actor,
        cfg.groups.strategy,
        num_intents=cfg.groups.num_intents,
        samples_per_intent=s,
        intent_predictor=actor.predict_intent,
        seed=cfg.seed,
        rank=dist.rank,
        world_size=dist.world_size,
    )
    optim = cfg.optim
    optimizer = torch.optim.Adam(
        policy.parameters(), lr=optim.lr, betas=optim.betas, eps=optim.eps, weight_decay=optim.weight_decay
    )
    it, best = 0, {"rfs/held_out": -1.0, "iteration": -1}
    if payload is not None:
        with run.validating():
            load_policy_state(policy, payload["model"], run.last_path)
        optimizer.load_state_dict(payload["optimizer"])
        loss_fn.load_state_dict(payload["loss"])  # the frozen reference travels with the loss
        collector.load_state_dict(payload["collector"])
        set_rng_state(payload["rng"], {"collector": collector.generator})
        it, best = payload["iteration"], payload["best"]
    logger = run.start(
        it,
        total=optim.iterations,
        desc=f"grpo {cfg.run.exp_name} [{cfg.groups.strategy}]",
        saved_at=it if payload is not None else None,
    )

    def checkpoint(path: Path, at: int) -> None:
        run.save(
            path,
            lambda: {
                "kind": "grpo",
                "iteration": at,
                "model": policy.state_dict(),
                "model_config": sft["model_config"],
                "optimizer": optimizer.state_dict(),
                "loss": loss_fn.state_dict(),
                "collector": dict(collector.state_dict()),
                "rng": rng_state({"collector": collector.generator}),
                "config": config_dict(cfg),
                "best": best,
                "sft_checkpoint": cfg.init.sft_checkpoint,
                "unconditional": unconditional,
                "dataset_hash": bench.meta.get("content_hash"),
            },
            at=at,
            finite={"model": policy.state_dict(), "optimizer": optimizer.state_dict()},
        )

    def run_eval(at: int) -> None:
        with timeit("eval"):  # sharded over the ranks; every rank gets the metrics, keeps the same best
            metrics = evaluate_on_pool(
                policy,
                pool,
                held,
                cfg_weight=cfg.eval.cfg_weight,
                num_steps=cfg.eval.num_steps,
                unconditional=unconditional,  # ordinary SFT (and the 'none' control on it) decodes with NULL
                adherence_weights=cfg.eval.adherence_weights,
                adherence_slopes=cfg.eval.adherence_slopes,
                best_of=False,
                dist=dist,
            )
        logger.log(at, {f"eval/{k}": v for k, v in metrics.items()})
        if dist.is_main:
            tqdm.write(f"[grpo] iteration {at}: " + console_summary(metrics, cfg.eval.cfg_weight))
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
            err = dist.max(check_replay(actor, batch))
            if dist.is_main:
                tqdm.write(f"[grpo] replay check passed: max |log ratio| = {err:.2e} before the first update")
        batch.set(keys.REWARD, batch.get(("next", keys.REWARD)).squeeze(-1))
        stats = []
        with timeit("update"):
            for _ in range(optim.update_epochs):
                # Minibatches are whole scene groups drawn over the *global* batch (every rank draws the same
                # permutation), so under torchrun each rank weights its share and one all-reduce gives the
                # one-process gradient. A TorchRL ReplayBuffer with GroupAdvantage (docs/api.md) samples samples,
                # not groups, per process: right for one process, not for group-atomic sharded minibatches.
                groups = cfg.groups.scenes_per_batch
                for mb in torch.randperm(groups, generator=collector.generator).chunk(optim.minibatches):
                    out, loss = minibatch_loss(loss_fn, batch, mb, dist)
                    if not torch.isfinite(out["loss_objective"] + out["loss_kl_ref"]):
                        detail = f" ({out['loss_objective'].item()} + {out['loss_kl_ref'].item()})"
                        run.nan_stop("non-finite loss", it + 1, detail)
                    # A minibatch of only zero-spread groups carries no signal (DAPO-style filtering, not in DIAL):
                    # no step, so neither its zero gradient nor Adam's momentum moves the weights.
                    skip = float(out["zero_spread_fraction"]) >= 1.0
                    optimizer.zero_grad(set_to_none=True)
                    if loss is not None and not skip:
                        loss.backward()
                    dist.sum_gradients(policy.parameters())
                    grad_norm = torch.nn.utils.clip_grad_norm_(policy.parameters(), optim.grad_clip)
                    run.check_finite(it + 1, **{"gradient norm": grad_norm})
                    if not skip:
                        optimizer.step()
                    stats.append(
                        {**{k: float(v) for k, v in out.items()}, "grad_norm": float(grad_norm), "skipped": float(skip)}
                    )
        it += 1
        run.bar.update(1)
        mean = {k: sum(d[k] for d in stats) / len(stats) for k in stats[0]}
        phases = timeit.todict(percall=False)
        if it % cfg.run.log_every == 0 or it == optim.iterations:
            shared = dist.mean(  # equal shares per rank: the mean of the ranks' means is the global mean
                {
                    "train/reward": batch.get(keys.REWARD).mean(),
                    "train/rfs": batch.get(("next", keys.RFS)).mean(),
                    "time/collect_s": phases["collect"],
                    "time/policy_s": collector.timings["policy"],
                    "time/reward_s": collector.timings["env_step"],
                    "time/update_s": phases["update"],
                }
            )
            logger.log(
                it,
                {
                    **{f"losses/{k}": v for k, v in mean.items() if k.startswith("loss")},
                    **{f"train/{k}": v for k, v in mean.items() if not k.startswith("loss")},
                    **shared,
                },
            )
        run.bar.set_postfix(reward=f"{float(batch.get(keys.REWARD).mean()):.2f}", clip=f"{mean['clip_fraction']:.2f}")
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
    if not dist.is_main:
        return best_path
    print(
        f"[grpo] selected (best held-out) checkpoint: {best_path.resolve()} at iteration {best['iteration']}: "
        f"held-out RFS {best['rfs/held_out']:.3f}, full {best.get('rfs/full', float('nan')):.3f}"
    )
    print(f"[grpo] run directory {run.run_dir.resolve()}; final checkpoint: {run.last_path.resolve()}")
    return best_path


if __name__ == "__main__":
    from dial_trl.runtime.cli import run_cli

    run_cli(main, "grpo_multi_intent")
