"""A one-step TorchRL environment over rater-labelled scenes (DIAL §3.2: one GRPO "prompt" = one scene).

Batch layout [G, K]: ``reset`` draws G scenes from the dataset (without replacement within an epoch of the
scene order, reshuffled every epoch) and repeats each K times along the last dimension, so the K proposals of
a scene form one group. ``step`` takes trajectories ``action`` [G, K, 20, 2] (metres, ego frame) and returns the
training reward from a pluggable ``reward_fn`` (default: DIAL's shaped RFS, softmax τ = 0.3, dense anchors), plus
the standard RFS and its trust-region flag. Every step ends the episode (``done`` = ``terminated`` = True).

Observations: the frame keys the policy reads, the raters and their padding mask (privileged; only rewards use
them; padding raters never count twice in the reward), the logged
future's intent (``scene.gt_intent``), the top-rated rater trajectory's intent (``scene.top_rater_intent``),
the dataset index of the scene (``scene.index``) and a unique ``group_id`` per drawn scene.

Multi-process (torchrun): with ``world_size`` N the env of rank r has batch [G / N, K] and holds
groups r·G/N … (r + 1)·G/N − 1 of the global draw of G scenes, which every rank makes from the same seeded scene
order; so the ranks' groups together are the single-process batch, and its sampler state is the same on every
rank and at every world size (a checkpoint resumes at another N).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from dial_trl import keys
from dial_trl.intents import logged_and_top_rater_intents
from dial_trl.rewards.rfs import rater_feedback_score, shaped_rfs

GT_INTENT = keys.SCENE_GT_INTENT  # names kept for the env's users; the keys live in dial_trl.keys
TOP_RATER_INTENT = keys.SCENE_TOP_RATER_INTENT
SCENE_INDEX = keys.SCENE_INDEX

#: ``reward_fn(pred [G, K, 20, 2], raters [G, R, 20, 2], labels [G, R], init_speed [G], rater_mask [G, R])``
RewardFn = Callable[[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]


def default_reward(
    pred: torch.Tensor,
    rater_trajectories: torch.Tensor,
    rater_scores: torch.Tensor,
    init_speed: torch.Tensor,
    rater_mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """DIAL's main training reward (§3.3): label-softmax over raters, τ = 0.3, anchors 1…5 s, floor on; padding
    raters (``rater_mask`` False) are weighted zero."""
    return shaped_rfs(
        pred,
        rater_trajectories,
        rater_scores,
        init_speed,
        aggregation="softmax",
        temperature=0.3,
        rater_mask=rater_mask,
    ).score


class SceneBanditEnv(EnvBase):
    """One-step env over scenes; see the module doc. ``scenes`` is a TensorDict [N] with the frame schema and
    rater keys (e.g. :attr:`dial_trl.data.FrameTable.frames` of the RFS pool, or its RL-train subset).
    ``num_scenes`` G scene groups per step (DIAL §4.1: 4) of ``group_size`` K samples each (DIAL §3.2: 16)."""

    batch_locked = True

    def __init__(
        self,
        scenes: TensorDictBase,
        num_scenes: int = 4,
        group_size: int = 16,
        reward_fn: RewardFn = default_reward,
        *,
        image_keys: Sequence[str] = (keys.BEV,),
        seed: int = 0,
        device: str | torch.device = "cpu",
        rank: int = 0,
        world_size: int = 1,
    ):
        if world_size < 1 or not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} of world_size {world_size}: need 0 <= rank < world_size")
        if num_scenes % world_size:
            raise ValueError(
                f"{num_scenes} scene groups per batch do not divide over {world_size} processes (a group never "
                f"spans two ranks): choose a multiple of {world_size}"
            )
        self.rank, self.world_size = rank, world_size
        super().__init__(device=device, batch_size=torch.Size([num_scenes // world_size, group_size]))
        if scenes.batch_dims != 1 or scenes.batch_size[0] < num_scenes:
            raise ValueError(f"need a [N >= {num_scenes}] TensorDict of scenes, got {scenes.batch_size}")
        for k in (keys.RATER_TRAJECTORIES, keys.RATER_SCORES, keys.ACTION, *keys.OBSERVATION_KEYS, *image_keys):
            if k not in scenes.keys():
                raise KeyError(f"scenes lack {k!r}")
        self.image_keys = tuple(image_keys)
        self.reward_fn = reward_fn
        self.scenes = scenes.select(
            keys.RATER_TRAJECTORIES, keys.RATER_SCORES, keys.ACTION, *keys.OBSERVATION_KEYS, *self.image_keys
        ).to(self.device)
        # The padding mask rides with the raters (all real when the scenes carry none, as the benchmark's do).
        mask = scenes.get(keys.RATER_MASK, None)
        self.scenes[keys.RATER_MASK] = (
            torch.ones_like(self.scenes[keys.RATER_SCORES], dtype=torch.bool)
            if mask is None
            else mask.to(self.device, torch.bool)
        )
        gt, top = logged_and_top_rater_intents(
            self.scenes[keys.ACTION],
            self.scenes[keys.RATER_TRAJECTORIES],
            self.scenes[keys.RATER_SCORES],
            self.scenes[keys.INIT_SPEED],
        )
        self.scenes[GT_INTENT] = gt.reshape(-1, 1)
        self.scenes[TOP_RATER_INTENT] = top.reshape(-1, 1)
        self.num_scenes, self.group_size = num_scenes, group_size
        self._order = torch.empty(0, dtype=torch.long)
        self._cursor = 0
        self._groups_drawn = 0
        self._rng = torch.Generator().manual_seed(seed)
        self._make_specs()

    def _make_specs(self) -> None:
        b = self.batch_size
        obs = {}
        for k in (keys.STATE, keys.INIT_SPEED, keys.RATER_TRAJECTORIES, keys.RATER_SCORES):
            obs[k] = Unbounded(shape=(*b, *self.scenes[k].shape[1:]), dtype=torch.float32, device=self.device)
        for k in self.image_keys:
            x = self.scenes[k]
            if x.dtype == torch.uint8:
                obs[k] = Bounded(0, 255, shape=(*b, *x.shape[1:]), dtype=torch.uint8, device=self.device)
            else:
                obs[k] = Unbounded(shape=(*b, *x.shape[1:]), dtype=x.dtype, device=self.device)
        obs[keys.ROUTE] = Categorical(4, shape=(*b, 1), dtype=torch.int64, device=self.device)
        obs[keys.RATER_MASK] = Categorical(2, shape=(*b, keys.NUM_RATERS), dtype=torch.bool, device=self.device)
        for k in (GT_INTENT, TOP_RATER_INTENT):
            obs[k] = Categorical(8, shape=(*b, 1), dtype=torch.int64, device=self.device)
        obs[SCENE_INDEX] = Unbounded(shape=(*b, 1), dtype=torch.int64, device=self.device)
        obs[keys.GROUP_ID] = Unbounded(shape=b, dtype=torch.int64, device=self.device)
        self.observation_spec = Composite(obs, shape=b)
        self.action_spec = Unbounded(shape=(*b, keys.FUTURE_STEPS, keys.WAYPOINT_DIM), device=self.device)
        self.reward_spec = Unbounded(shape=(*b, 1), device=self.device)
        self.full_done_spec = Composite(
            done=Categorical(2, shape=(*b, 1), dtype=torch.bool, device=self.device),
            terminated=Categorical(2, shape=(*b, 1), dtype=torch.bool, device=self.device),
            truncated=Categorical(2, shape=(*b, 1), dtype=torch.bool, device=self.device),
            shape=b,
        )
        # Standard RFS and trust-region flag ride along in the step output, next to the reward.
        self.full_reward_spec = Composite(
            reward=Unbounded(shape=(*b, 1), device=self.device),
            rfs=Unbounded(shape=(*b, 1), device=self.device),
            rfs_inside=Categorical(2, shape=(*b, 1), dtype=torch.bool, device=self.device),
            shape=b,
        )

    def _draw(self) -> torch.Tensor:
        # Epochs of randperm drawn by hand rather than torch's RandomSampler: the draw is of the *global* batch on
        # every rank (each keeps its slice, module doc) and its state is two numbers and a generator, which a GRPO
        # checkpoint holds; a DistributedSampler shards the scenes instead, so a run's batches would depend on its
        # world size.
        idx = []
        while len(idx) < self.num_scenes:
            if self._cursor >= self._order.numel():
                self._order = torch.randperm(self.scenes.batch_size[0], generator=self._rng)
                self._cursor = 0
            take = min(self.num_scenes - len(idx), self._order.numel() - self._cursor)
            idx += self._order[self._cursor : self._cursor + take].tolist()
            self._cursor += take
        return torch.tensor(idx, device=self.device)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        g, k = self.batch_size
        first = self.rank * g  # this rank's groups of the global draw (module doc)
        idx = self._draw()[first : first + g]
        drawn = self.scenes[idx]
        out = drawn.select(*self.observation_spec.keys(True, True), strict=False).unsqueeze(1).expand(g, k).clone()
        out[SCENE_INDEX] = idx.reshape(g, 1, 1).expand(g, k, 1).clone()
        ids = self._groups_drawn + first + torch.arange(g, device=self.device)
        out[keys.GROUP_ID] = ids.reshape(g, 1).expand(g, k).clone()
        self._groups_drawn += self.num_scenes
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get(keys.ACTION)
        # Raters and speed are shared along the group dimension: score [G, K] against [G, 3] without copies.
        raters = tensordict.get(keys.RATER_TRAJECTORIES)[:, 0]
        labels = tensordict.get(keys.RATER_SCORES)[:, 0]
        mask = tensordict.get(keys.RATER_MASK)[:, 0]
        v = tensordict.get(keys.INIT_SPEED)[:, 0].reshape(-1)
        reward = self.reward_fn(action, raters, labels, v, mask)
        std = rater_feedback_score(action, raters, labels, v)
        b = self.batch_size
        done = torch.ones(*b, 1, dtype=torch.bool, device=self.device)
        return TensorDict(
            {
                keys.REWARD: reward.reshape(*b, 1).float(),
                keys.RFS: std.score.reshape(*b, 1).float(),
                keys.RFS_INSIDE: std.inside.reshape(*b, 1),
                keys.DONE: done,
                keys.TERMINATED: done.clone(),
                keys.TRUNCATED: torch.zeros_like(done),
                **{k: tensordict.get(k) for k in self.observation_spec.keys(True, True)},
            },
            batch_size=b,
        )

    def _set_seed(self, seed: int | None) -> None:
        self._rng.manual_seed(int(seed or 0))
        self._order = torch.empty(0, dtype=torch.long)
        self._cursor = 0

    def sampler_state(self) -> dict:
        """The scene-order state, so a resumed run draws the same scenes."""
        return {
            "rng": self._rng.get_state(),
            "order": self._order,
            "cursor": self._cursor,
            "groups_drawn": self._groups_drawn,
        }

    def load_sampler_state(self, state: dict) -> None:
        self._rng.set_state(state["rng"])
        self._order, self._cursor, self._groups_drawn = state["order"], state["cursor"], state["groups_drawn"]
