"""The intent-conditioned flow policy: model, samplers with path log-probs, TensorDict actors, normaliser."""

from dial_trl.policy.actor import DeploymentPolicy, FlowPathDistribution, IntentFlowActor, check_replay
from dial_trl.policy.deployment import Deployment, deploy, eval_mode, intent_logits, ode_decode
from dial_trl.policy.guidance import ADAPTIVE_SLOPE, DEPLOYMENT_WEIGHT, adaptive_cfg_weight
from dial_trl.policy.model import FlowPolicy
from dial_trl.policy.normalizer import Normalizer
from dial_trl.policy.samplers import SAMPLERS, replay_step_log_prob, sample_chain

__all__ = [
    "ADAPTIVE_SLOPE",
    "DEPLOYMENT_WEIGHT",
    "SAMPLERS",
    "Deployment",
    "DeploymentPolicy",
    "FlowPathDistribution",
    "FlowPolicy",
    "IntentFlowActor",
    "Normalizer",
    "adaptive_cfg_weight",
    "check_replay",
    "deploy",
    "eval_mode",
    "intent_logits",
    "ode_decode",
    "replay_step_log_prob",
    "sample_chain",
]
