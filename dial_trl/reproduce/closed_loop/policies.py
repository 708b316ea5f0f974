"""Policies that drive in the closed loop.

A policy sees the observation a dataset frame holds (:func:`dial_trl.benchmark.frames.make_observation`: ego
history, speed, routing command, BEV raster, numpy arrays) every 0.5 s and returns a :class:`Plan`: 20 waypoints at
0.25 … 5 s in the ego frame (+x forward, +y left, metres), which the tracking controller follows.

- :class:`Demonstrator`: the IDM/MOBIL driver that logged the dataset keeps driving (``drives_itself``: no plan is
  tracked; its executed future stands in for its plan when plans are scored);
- :class:`CheckpointPolicy`: an SFT or GRPO checkpoint, deployed as everywhere else
  (:func:`dial_trl.policy.deployment.deploy`: classifier intent + CFG, or NULL for ordinary SFT; or one forced
  intent for every plan);
- :class:`LogReplay`: the demonstrator's own next 5 s (from the reference route) as the plan, tracked by the
  controller — what the controller alone costs, since the plans are the logged driver's;
- :class:`ConstantVelocity`: the current velocity held for 5 s (in the ego frame);
- :class:`StandStill`: every plan stays where the ego is (it brakes to a stop and stays).

:class:`PolicySpec` names a policy by plain values, so worker processes can build their own copy.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Protocol

import numpy as np

from dial_trl import keys
from dial_trl.flow_time import NUM_STEPS
from dial_trl.policy.guidance import DEPLOYMENT_WEIGHT

POLICY_KINDS = ("checkpoint", "demonstrator", "log_replay", "constant_velocity", "stand_still")
_TIMES = np.arange(1, keys.FUTURE_STEPS + 1) * 0.25


@dataclasses.dataclass
class Plan:
    trajectory: np.ndarray  # [20, 2] metres, ego frame
    intent: int | None = None  # the intent it was decoded with, where the policy has one


class ClosedLoopPolicy(Protocol):
    name: str
    drives_itself: bool  # True: the simulator's own driver keeps the ego (no plan is tracked)

    def plan(self, observation: Mapping[str, np.ndarray]) -> Plan | None: ...


class Demonstrator:
    """The logged driver (highway-env's IDM/MOBIL with the episode's style) drives; nothing is planned."""

    name = "demonstrator"
    drives_itself = True

    def plan(self, observation: Mapping[str, np.ndarray]) -> Plan | None:
        return None


class LogReplay:
    """Plan the demonstrator's next 5 s from where the ego is matched on the reference route (the runner calls
    :meth:`set_reference_future` before every plan)."""

    name = "log_replay"
    drives_itself = False

    def __init__(self) -> None:
        self._future: np.ndarray | None = None

    def set_reference_future(self, future_ego: np.ndarray) -> None:
        self._future = np.asarray(future_ego, dtype=np.float32)

    def plan(self, observation: Mapping[str, np.ndarray]) -> Plan:
        if self._future is None:
            raise RuntimeError("log_replay needs the reference future (set_reference_future) before each plan")
        return Plan(self._future)


class ConstantVelocity:
    """Keep the current velocity vector (ego frame) for 5 s: p(t) = t · (v_x, v_y)."""

    name = "constant_velocity"
    drives_itself = False

    def plan(self, observation: Mapping[str, np.ndarray]) -> Plan:
        v = np.asarray(observation[keys.STATE], dtype=float)[-1, 2:4]
        return Plan((_TIMES[:, None] * v[None]).astype(np.float32))


class StandStill:
    """Every waypoint at the ego's current position: brake to a standstill and stay."""

    name = "stand_still"
    drives_itself = False

    def plan(self, observation: Mapping[str, np.ndarray]) -> Plan:
        return Plan(np.zeros((keys.FUTURE_STEPS, keys.WAYPOINT_DIM), dtype=np.float32))


class CheckpointPolicy:
    """An SFT or GRPO checkpoint, decoded as deployed (DIAL §3.1): classifier intent → ODE with CFG weight
    ``cfg_weight`` (ordinary SFT: NULL intent, no guidance), or the fixed ``intent`` for every plan."""

    drives_itself = False

    def __init__(
        self, path: str, *, cfg_weight: float = DEPLOYMENT_WEIGHT, num_steps: int = NUM_STEPS, intent: int | None = None
    ):
        import torch

        from dial_trl.intents import NUM_INTENTS
        from dial_trl.runtime.policy_io import policy_from_checkpoint

        self.policy, payload = policy_from_checkpoint(path)
        self.policy.eval()
        self.unconditional = bool(payload.get("unconditional"))
        if intent is not None and self.unconditional:
            raise ValueError(f"{path} is an ordinary-SFT checkpoint (no intents): it cannot be given --intent")
        if intent is not None and not 0 <= int(intent) < NUM_INTENTS:
            raise ValueError(f"intent {intent} is not one of the {NUM_INTENTS} driving intents")
        self.cfg_weight, self.num_steps = cfg_weight, num_steps
        self.intent = None if intent is None else torch.tensor([int(intent)])
        self.name = str(path)

    def plan(self, observation: Mapping[str, np.ndarray]) -> Plan:
        from dial_trl.data import frames_to_tensordict
        from dial_trl.policy.deployment import deploy

        obs = frames_to_tensordict([observation])
        out = deploy(
            self.policy,
            obs,
            cfg_weight=self.cfg_weight,
            num_steps=self.num_steps,
            unconditional=self.unconditional,
            intent=self.intent,
        )
        return Plan(out.trajectory[0].numpy().astype(np.float32), int(out.intent[0]))


@dataclasses.dataclass(frozen=True)
class PolicySpec:
    """A policy named by plain values (picklable for worker processes); :meth:`build` makes it."""

    kind: str
    checkpoint: str = ""
    intent: int | None = None
    cfg_weight: float = DEPLOYMENT_WEIGHT
    num_steps: int = NUM_STEPS

    def __post_init__(self) -> None:
        if self.kind not in POLICY_KINDS:
            raise ValueError(f"unknown policy {self.kind!r}; one of {POLICY_KINDS}")
        if (self.kind == "checkpoint") != bool(self.checkpoint):
            raise ValueError("a checkpoint policy needs a checkpoint path, and only it takes one")
        if self.intent is not None and self.kind != "checkpoint":
            raise ValueError(f"--intent needs an intent-conditioned checkpoint; the {self.kind} policy has no intents")

    @property
    def label(self) -> str:
        return self.checkpoint if self.kind == "checkpoint" else self.kind

    def build(self) -> ClosedLoopPolicy:
        if self.kind == "checkpoint":
            return CheckpointPolicy(
                self.checkpoint, cfg_weight=self.cfg_weight, num_steps=self.num_steps, intent=self.intent
            )
        return {
            "demonstrator": Demonstrator,
            "log_replay": LogReplay,
            "constant_velocity": ConstantVelocity,
            "stand_still": StandStill,
        }[self.kind]()
