"""TorchRL losses: stage-1 flow matching with CFG dropout, stage-2 multi-intent GRPO and its update step."""

from dial_trl.objectives.flow_matching import DEFAULT_P_DROP, FlowMatchingLoss
from dial_trl.objectives.grpo import (
    CLIP_EPSILON,
    KL_COEF,
    GroupAdvantage,
    MultiIntentGRPOLoss,
    group_advantages,
    group_relative_advantages,
    grouped_advantages,
)
from dial_trl.objectives.grpo_update import NonFiniteUpdate, SceneGroupSampler, grpo_update, scene_group_buffer

__all__ = [
    "CLIP_EPSILON",
    "DEFAULT_P_DROP",
    "KL_COEF",
    "FlowMatchingLoss",
    "GroupAdvantage",
    "MultiIntentGRPOLoss",
    "NonFiniteUpdate",
    "SceneGroupSampler",
    "group_advantages",
    "group_relative_advantages",
    "grouped_advantages",
    "grpo_update",
    "scene_group_buffer",
]
