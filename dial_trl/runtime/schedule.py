"""Learning-rate schedules of the recipes.

LeRobot's schedulers (``lerobot.optim.schedulers``) are built from its own training configs and saved beside a
checkpoint directory; the recipes need one multiplier function of the step for ``torch.optim.lr_scheduler.LambdaLR``,
whose state is then part of the one checkpoint file."""

from __future__ import annotations

import math


def warmup_cosine(step: int, warmup: int, total: int, final_fraction: float = 0.1) -> float:
    """LR multiplier: linear warm-up to 1 over ``warmup`` steps, cosine decay to ``final_fraction`` at ``total``."""
    if step < warmup:
        return (step + 1) / max(warmup, 1)
    progress = min((step - warmup) / max(total - warmup, 1), 1.0)
    return final_fraction + (1 - final_fraction) * 0.5 * (1 + math.cos(math.pi * progress))
