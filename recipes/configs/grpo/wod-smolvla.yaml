# Multi-intent GRPO (C = 8, S = 2, K = 16; DIAL §4.1) from the SmolVLA SFT of recipes/configs/sft/wod-smolvla.yaml
# on converted WOD-E2E: the RL-train scenes of its rater-labelled pool, the default training reward (DIAL Table 4), on a GPU (docs/vla.md).
run:
  exp_name: wod-smolvla
  device: cuda
init:
  sft_checkpoint: runs/sft/wod-smolvla/checkpoints/last.pt
precision: bf16
