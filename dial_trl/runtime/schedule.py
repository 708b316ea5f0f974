"""Learning-rate schedules of the recipes."""

from __future__ import annotations

import math


def warmup_cosine(step: int, warmup: int, total: int, final_fraction: float = 0.1) -> float:
    """LR multiplier: linear warm-up to 1 over ``warmup`` steps, cosine decay to ``final_fraction`` at ``total``."""
    if step < warmup:
        return (step + 1) / max(warmup, 1)
    progress = min((step - warmup) / max(total - warmup, 1), 1.0)
    return final_fraction + (1 - final_fraction) * 0.5 * (1 + math.cos(math.pi * progress))
