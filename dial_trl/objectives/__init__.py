"""TorchRL losses: stage-1 flow matching with CFG dropout, stage-2 multi-intent GRPO."""

from dial_trl.objectives.flow_matching import DEFAULT_P_DROP, FlowMatchingLoss
from dial_trl.objectives.grpo import (
    CLIP_EPSILON,
    KL_COEF,
    GroupAdvantage,
    MultiIntentGRPOLoss,
    group_advantages,
    grouped_advantages,
)

__all__ = [
    "CLIP_EPSILON",
    "DEFAULT_P_DROP",
    "KL_COEF",
    "FlowMatchingLoss",
    "GroupAdvantage",
    "MultiIntentGRPOLoss",
    "group_advantages",
    "grouped_advantages",
]
