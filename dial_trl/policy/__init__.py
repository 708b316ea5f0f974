"""The intent-conditioned flow policy: model, samplers with path log-probs, TensorDict actors, normaliser."""

from dial_trl.policy.actor import DeploymentPolicy, FlowPathDistribution, IntentFlowActor, check_replay
from dial_trl.policy.model import FlowPolicy
from dial_trl.policy.normalizer import Normalizer
from dial_trl.policy.samplers import SAMPLERS, replay_step_log_prob, sample_chain

__all__ = [
    "SAMPLERS",
    "DeploymentPolicy",
    "FlowPathDistribution",
    "FlowPolicy",
    "IntentFlowActor",
    "Normalizer",
    "check_replay",
    "replay_step_log_prob",
    "sample_chain",
]
