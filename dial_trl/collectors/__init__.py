"""TorchRL collectors: the grouped multi-intent collector of DIAL §3.2."""

from dial_trl.collectors.multi_intent import (
    STRATEGIES,
    MultiIntentCollector,
    assign_intents,
    group_layout,
    intent_layout,
    intents_and_samples,
    split_group,
)

__all__ = [
    "STRATEGIES",
    "MultiIntentCollector",
    "assign_intents",
    "group_layout",  # deprecated: split_group
    "intent_layout",  # deprecated: intents_and_samples
    "intents_and_samples",
    "split_group",
]
