"""Learning-rate schedules of the recipes.

LeRobot's schedulers (``lerobot.optim.schedulers``) are built from its own training configs and saved beside a
checkpoint directory; the recipes need one multiplier function of the step for ``torch.optim.lr_scheduler.LambdaLR``,
whose state is then part of the one checkpoint file. Why not torch's ``SequentialLR(LinearLR, CosineAnnealingLR)``: it
reaches the same schedule through the schedulers' chainable form, each step's rate computed from the previous one,
which drifts from the closed form in the last digits over thousands of steps and makes the rate depend on the
history of ``step()`` calls; one closed-form multiplier under ``LambdaLR`` is exact at every step and resumes from
one counter."""

from __future__ import annotations

import math


def warmup_cosine(step: int, warmup: int, total: int, final_fraction: float = 0.1) -> float:
    """LR multiplier: linear warm-up to 1 over ``warmup`` steps, cosine decay to ``final_fraction`` at ``total``."""
    if step < warmup:
        return (step + 1) / max(warmup, 1)
    progress = min((step - warmup) / max(total - warmup, 1), 1.0)
    return final_fraction + (1 - final_fraction) * 0.5 * (1 + math.cos(math.pi * progress))
