# Multi-intent GRPO from the tiny SmolVLA of `python recipes/sft.py --preset smoke-vla` (dial_trl/policy/vla.py):
# the smoke preset's settings on that checkpoint; CPU, offline. Tests and docs/vla.md.
run:
  exp_name: smoke-vla
  checkpoint_every: 2
init:
  sft_checkpoint: runs/sft/smoke-vla/checkpoints/last.pt
groups:
  scenes_per_batch: 2
sampler:
  num_steps: 4
reward:
  floor: false
optim:
  iterations: 2
  lr: 1.0e-4
eval:
  every: 2
  num_steps: 4
