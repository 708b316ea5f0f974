"""dial_trl: DIAL (Driving-Intent-Amplified reinforcement Learning) on TorchRL.

Stage 1 trains an intent-conditioned flow-matching trajectory head with classifier-free guidance (DIAL §3.1);
stage 2 runs multi-intent GRPO over intent-balanced rollout groups scored by the WOD-E2E Rater Feedback Score
(DIAL §3.2–3.4). Modules are named after the paper's concepts: :mod:`dial_trl.intents`,
:mod:`dial_trl.rewards.rfs`, :mod:`dial_trl.flow_time`, :mod:`dial_trl.keys`, :mod:`dial_trl.splits`.
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

#: The public API at the package root, loaded on first use (``import dial_trl`` stays light: no torch import).
_EXPORTS = {
    "FlowPolicy": "dial_trl.policy",
    "Normalizer": "dial_trl.policy",
    "IntentFlowActor": "dial_trl.policy",
    "DeploymentPolicy": "dial_trl.policy",
    "FlowMatchingLoss": "dial_trl.objectives",
    "MultiIntentGRPOLoss": "dial_trl.objectives",
    "GroupAdvantage": "dial_trl.objectives",
    "MultiIntentCollector": "dial_trl.collectors",
    "SceneBanditEnv": "dial_trl.envs",
    "rater_feedback_score": "dial_trl.rewards",
    "shaped_rfs": "dial_trl.rewards",
    "evaluate_on_pool": "dial_trl.evaluation",
    "expected_best_of_k": "dial_trl.evaluation",
    "INTENT_NAMES": "dial_trl.intents",
    "NUM_INTENTS": "dial_trl.intents",
    "NULL_INTENT": "dial_trl.intents",
}
__all__ = ["__version__", *_EXPORTS]


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        value = getattr(importlib.import_module(_EXPORTS[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'dial_trl' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(__all__)
