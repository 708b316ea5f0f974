"""Normalisation statistics of actions and ego states, fitted on the training dataset and saved as buffers.

Actions (and the flow chain) live in normalised space a_n = (a − μ)/σ per waypoint coordinate, as in pi0 /
lerobot. A near-constant dimension (σ below :data:`MIN_STD`, e.g. the t = 0 past state, which is exactly the
origin) keeps σ = 1, so it is centred but never blown up by a tiny divisor.

Why not TorchRL's ``ObservationNorm`` or LeRobot's normalisation processors: the statistics belong to the policy
(buffers in its state dict, so a checkpoint or a ``pretrained_model/`` carries them and the flow chain's log-probs
are in their space), they cover the action as well as the observation, and the guarded σ above has no counterpart
there; ``ObservationNorm`` is an env transform of observations, LeRobot's processors are part of its own policy
pipeline.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from dial_trl import keys

MIN_STD = 1e-2


def _guarded_std(x: torch.Tensor, dim: int = 0) -> torch.Tensor:
    std = x.double().std(dim=dim)
    return torch.where(std < MIN_STD, torch.ones_like(std), std).float()


class Normalizer(nn.Module):
    """Buffers ``action_mean/std`` [20, 2], ``state_mean/std`` [16, 6], ``speed_mean/std`` [1]."""

    def __init__(
        self,
        *,
        action_mean: torch.Tensor,
        action_std: torch.Tensor,
        state_mean: torch.Tensor,
        state_std: torch.Tensor,
        speed_mean: torch.Tensor,
        speed_std: torch.Tensor,
    ):
        super().__init__()
        for name, value in (
            ("action_mean", action_mean),
            ("action_std", action_std),
            ("state_mean", state_mean),
            ("state_std", state_std),
            ("speed_mean", speed_mean),
            ("speed_std", speed_std),
        ):
            self.register_buffer(name, value.detach().float().clone())
        if (self.action_std <= 0).any() or (self.state_std <= 0).any() or (self.speed_std <= 0).any():
            raise ValueError("normalisation std must be positive")

    @classmethod
    def fit(cls, actions: torch.Tensor, states: torch.Tensor, init_speed: torch.Tensor) -> Normalizer:
        """From training data: actions [N, 20, 2], states [N, 16, 6], init_speed [N] or [N, 1]."""
        if actions.shape[0] < 2:
            raise ValueError("need at least two frames to fit normalisation statistics")
        speed = init_speed.reshape(-1, 1)
        return cls(
            action_mean=actions.double().mean(0).float(),
            action_std=_guarded_std(actions),
            state_mean=states.double().mean(0).float(),
            state_std=_guarded_std(states),
            speed_mean=speed.double().mean(0).float(),
            speed_std=_guarded_std(speed),
        )

    @classmethod
    def identity(cls) -> Normalizer:
        a, s = (keys.FUTURE_STEPS, keys.WAYPOINT_DIM), (keys.PAST_STEPS, keys.STATE_DIM)
        return cls(
            action_mean=torch.zeros(a),
            action_std=torch.ones(a),
            state_mean=torch.zeros(s),
            state_std=torch.ones(s),
            speed_mean=torch.zeros(1),
            speed_std=torch.ones(1),
        )

    def normalize_action(self, a: torch.Tensor) -> torch.Tensor:
        return (a - self.action_mean) / self.action_std

    def denormalize_action(self, a: torch.Tensor) -> torch.Tensor:
        return a * self.action_std + self.action_mean

    def normalize_state(self, s: torch.Tensor) -> torch.Tensor:
        return (s - self.state_mean) / self.state_std

    def normalize_speed(self, v: torch.Tensor) -> torch.Tensor:
        return (v - self.speed_mean) / self.speed_std


def fit_normalizer(frames: Any) -> Normalizer:
    return Normalizer.fit(frames[keys.ACTION], frames[keys.STATE], frames[keys.INIT_SPEED])
