"""TorchRL environments: the one-step scene bandit that GRPO samples groups from."""

from dial_trl.envs.scene_bandit import GT_INTENT, SCENE_INDEX, TOP_RATER_INTENT, SceneBanditEnv, default_reward
from dial_trl.envs.synthetic import synthetic_scenes

__all__ = ["GT_INTENT", "SCENE_INDEX", "TOP_RATER_INTENT", "SceneBanditEnv", "default_reward", "synthetic_scenes"]
