"""The pieces of the GRPO recipe, built from its config (as TorchRL's sota-implementations keep their ``utils_*.py``
beside each recipe): the scene env, the flow actor, the loss, the grouped collector, the optimizer and the replay
buffer of scene groups; the checkpoint payload; the iteration's update and logged metrics; the evaluation.
``recipes/grpo_multi_intent.py`` reads top to bottom with these."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.data import ReplayBuffer

from dial_trl import keys
from dial_trl.collectors.multi_intent import MultiIntentCollector
from dial_trl.envs.scene_bandit import SceneBanditEnv
from dial_trl.evaluation.rfs_eval import evaluate_on_pool
from dial_trl.files import file_sha256
from dial_trl.objectives.grpo import MultiIntentGRPOLoss
from dial_trl.objectives.grpo_update import NonFiniteUpdate, grpo_update, scene_group_buffer
from dial_trl.policy.actor import IntentFlowActor
from dial_trl.policy.model import FlowPolicy
from dial_trl.rewards.rfs import make_reward_fn
from dial_trl.runtime.checkpoint import CheckpointError, rng_state
from dial_trl.runtime.config import config_dict
from dial_trl.runtime.distributed import Distributed
from dial_trl.runtime.run_loop import TrainingRun
from recipes.configuration_grpo import GRPOConfig


@dataclasses.dataclass
class GRPOParts:
    """Everything one GRPO run trains with."""

    env: SceneBanditEnv
    actor: IntentFlowActor
    loss_fn: MultiIntentGRPOLoss
    collector: MultiIntentCollector
    optimizer: torch.optim.Optimizer
    buffer: ReplayBuffer
    sft_sha256: str = ""  # the SFT checkpoint it started from (sft_identity)


def make_parts(
    cfg: GRPOConfig, policy: FlowPolicy, scenes: TensorDictBase, dist: Distributed, sft_sha256: str = ""
) -> GRPOParts:
    """The env over the RL-train ``scenes``, the actor, the loss (its frozen reference: the SFT weights), the
    collector, Adam and the buffer of whole scene groups (DIAL §3.2–3.4)."""
    env = SceneBanditEnv(  # [G, K]: scene groups x samples; the collector derives S = K / C (DIAL §3.2)
        scenes,
        cfg.groups.scenes_per_batch,
        cfg.groups.group_size,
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
        noise_window=sampler.window or None,
        noise_window_start="random" if sampler.window_random else sampler.window_start,
    )
    loss_fn = MultiIntentGRPOLoss(actor, **dataclasses.asdict(cfg.loss))
    collector = MultiIntentCollector(
        env,
        actor,
        cfg.groups.strategy,
        num_intents=cfg.groups.num_intents,
        intent_predictor=actor.predict_intent,
        seed=cfg.seed,
        rank=dist.rank,
        world_size=dist.world_size,
    )
    optim = cfg.optim
    optimizer = torch.optim.Adam(
        policy.parameters(), lr=optim.lr, betas=optim.betas, eps=optim.eps, weight_decay=optim.weight_decay
    )
    # Whole scene groups per element; minibatches drawn over the global batch from the collector's generator (its
    # state is checkpointed with the collector's), the same on every rank (dial_trl/objectives/grpo_update.py).
    buffer = scene_group_buffer(
        env.batch_size[0],
        collector.generator,
        num_minibatches=optim.minibatches,
        rank=dist.rank,
        world_size=dist.world_size,
        group_size=cfg.groups.group_size,
        reward_key=loss_fn.tensor_keys.reward,
        advantage_eps=loss_fn.advantage_eps,
        device=dist.device,
    )
    return GRPOParts(env, actor, loss_fn, collector, optimizer, buffer, sft_sha256)


def restore(parts: GRPOParts, payload: Mapping[str, Any]) -> None:
    """A resume's state, except the policy's weights (loaded, with their check, by the recipe)."""
    from dial_trl.runtime.checkpoint import set_rng_state

    parts.optimizer.load_state_dict(payload["optimizer"])
    parts.loss_fn.load_state_dict(payload["loss"])  # the frozen reference travels with the loss
    parts.collector.load_state_dict(payload["collector"])
    set_rng_state(payload["rng"], {"collector": parts.collector.generator})


def sft_identity(cfg: GRPOConfig, resumed: Mapping[str, Any] | None) -> str:
    """The sha256 of the SFT checkpoint the run starts from (kept in every checkpoint as ``sft_sha256``). A resume
    whose ``--init.sft_checkpoint`` now holds another model (retrained at that path) is refused: the run's weights
    and reference come from its own checkpoint, but its settings (the intents, the data) come from the SFT
    checkpoint, so the two would no longer belong together."""
    now = file_sha256(cfg.init.sft_checkpoint)
    recorded = (resumed or {}).get("sft_sha256")
    if recorded is not None and recorded != now:
        raise CheckpointError(
            f"{cfg.init.sft_checkpoint} is not the SFT checkpoint this run started from (sha256 {recorded[:12]}, "
            f"now {now[:12]}: retrained or replaced); point --init.sft_checkpoint at the original, or start a new run"
        )
    return recorded or now


def payload(parts: GRPOParts, cfg: GRPOConfig, at: int, best: dict, sft: Mapping[str, Any], data_hash: Any) -> dict:
    """What a GRPO checkpoint holds: everything a resume needs to continue bit for bit, and where it came from."""
    return {
        "kind": "grpo",
        "iteration": at,
        "model": parts.actor.policy.state_dict(),
        "model_config": sft["model_config"],
        "optimizer": parts.optimizer.state_dict(),
        "loss": parts.loss_fn.state_dict(),
        "collector": dict(parts.collector.state_dict()),
        "rng": rng_state({"collector": parts.collector.generator}),
        "config": config_dict(cfg),
        "best": best,
        "sft_checkpoint": cfg.init.sft_checkpoint,
        "sft_sha256": parts.sft_sha256,
        "unconditional": bool(sft.get("unconditional")),
        "dataset_hash": data_hash,
    }


def iteration_metrics(
    stats: list[dict[str, float]],
    batch: TensorDictBase,
    parts: GRPOParts,
    phases: Mapping[str, float],
    dist: Distributed,
) -> dict[str, float]:
    """The logged row of an iteration: the update's outputs averaged over its minibatches (``losses/*``,
    ``train/*``), the collected rewards and the phases' seconds (averaged over the ranks, whose shares are
    equal)."""
    mean = {k: sum(d[k] for d in stats) / len(stats) for k in stats[0]}
    shared = dist.mean(
        {
            "train/reward": batch.get(keys.REWARD).mean(),
            "train/rfs": batch.get(("next", keys.RFS)).mean(),
            "time/collect_s": phases["collect"],
            "time/policy_s": parts.collector.timings["policy"],
            "time/reward_s": parts.collector.timings["env_step"],
            "time/update_s": phases["update"],
        }
    )
    return {
        **{f"losses/{k}": v for k, v in mean.items() if k.startswith("loss")},
        **{f"train/{k}": v for k, v in mean.items() if not k.startswith("loss")},
        **shared,
    }


def update_on(
    batch: TensorDictBase, parts: GRPOParts, optim: Any, run: TrainingRun, dist: Distributed, it: int
) -> list[dict]:
    """The iteration's update: the collected groups into the buffer (DIAL eq. (3) advantages written with them),
    then ``update_epochs`` passes of one optimizer step per minibatch (DIAL eq. (4)); each step's statistics."""
    stats = []
    parts.buffer.empty()
    parts.buffer.extend(batch)
    for _ in range(optim.update_epochs):
        for minibatch in parts.buffer:  # [m, K]: this rank's groups of one minibatch of the global batch
            try:
                stats.append(
                    grpo_update(
                        parts.loss_fn,
                        parts.optimizer,
                        minibatch,
                        parts.buffer.sampler.share,
                        microbatch=optim.microbatch,
                        grad_clip=optim.grad_clip,
                        ranks=dist,
                    )
                )
            except NonFiniteUpdate as err:
                run.nan_stop(f"non-finite {err.what}", it + 1, err.detail)
    return stats


def evaluate(
    cfg: GRPOConfig,
    policy: FlowPolicy,
    pool: TensorDictBase,
    held: torch.Tensor,
    test: torch.Tensor | None,
    decode_null: bool,
    dist: Distributed,
) -> dict[str, float]:
    """The deployed decode's standard RFS on the selection (held-out) split, the test split where the run scores
    it, and adherence; ``decode_null``: the NULL decode (ordinary SFT, the plain control; ``--eval.decode``).
    Sharded over the ranks; every rank gets the metrics."""
    return evaluate_on_pool(
        policy,
        pool,
        held,
        cfg_weight=cfg.eval.cfg_weight,
        num_steps=cfg.eval.num_steps,
        unconditional=decode_null,
        adherence_weights=cfg.eval.adherence_weights,
        adherence_slopes=cfg.eval.adherence_slopes,
        best_of=False,
        test=test,
        dist=dist,
    )


#: Printed when an ordinary-SFT checkpoint starts an intent strategy (DIAL §4.2's control is ``none`` on it).
UNCONDITIONAL_WARNING = (
    "[grpo] warning: the SFT checkpoint was trained without intents (ordinary-SFT baseline); the plain "
    "Flow-GRPO control on it is --groups.strategy none"
)


def outcome(run: TrainingRun, best_path: Path, best: Mapping[str, Any], *, exported: Path) -> str:
    """The lines a finished run ends with: the selected checkpoint and its held-out RFS, the run directory, the
    exported policy."""
    return "\n".join(
        [
            f"[grpo] selected (best held-out) checkpoint: {best_path.resolve()} at iteration {best['iteration']}: "
            f"held-out RFS {best['rfs/held_out']:.3f}, full {best.get('rfs/full', float('nan')):.3f}",
            f"[grpo] run directory {run.run_dir.resolve()}; final checkpoint: {run.last_path.resolve()}",
            f"[grpo] selected policy for from_pretrained: {exported.resolve()}",
        ]
    )
