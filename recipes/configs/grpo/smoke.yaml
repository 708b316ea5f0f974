# Seconds on the smoke benchmark, and it learns: the tiny SFT model's rollouts are mostly outside every trust
# region, where the floored reward is a flat 4.0 (zero spread, zero advantage); without the floor they are graded.
run:
  exp_name: smoke
  checkpoint_every: 2
init:
  sft_checkpoint: runs/sft/smoke/checkpoints/last.pt
groups:
  scenes_per_batch: 2
sampler:
  num_steps: 4
reward:
  floor: false
optim:
  iterations: 4
  lr: 1.0e-4
eval:
  every: 2
  num_steps: 4
