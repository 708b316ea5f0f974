"""TorchRL environments: the one-step scene bandit that GRPO samples groups from."""
