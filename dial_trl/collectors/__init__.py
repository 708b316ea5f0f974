"""TorchRL collectors: the grouped multi-intent collector of DIAL §3.2."""

from dial_trl.collectors.multi_intent import (
    STRATEGIES,
    MultiIntentCollector,
    assign_intents,
    group_layout,
    intent_layout,
)

__all__ = ["STRATEGIES", "MultiIntentCollector", "assign_intents", "group_layout", "intent_layout"]
