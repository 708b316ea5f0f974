"""TorchRL losses: stage-1 flow matching with CFG dropout, stage-2 multi-intent GRPO."""
