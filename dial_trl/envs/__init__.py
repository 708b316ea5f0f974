"""TorchRL environments: the one-step scene bandit that GRPO samples groups from."""

from dial_trl.envs.scene_bandit import GT_INTENT, SCENE_INDEX, TOP_RATER_INTENT, SceneBanditEnv, default_reward

__all__ = ["GT_INTENT", "SCENE_INDEX", "TOP_RATER_INTENT", "SceneBanditEnv", "default_reward"]
