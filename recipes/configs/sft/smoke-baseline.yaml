# The smoke preset's ordinary-SFT twin (no intents).
run:
  exp_name: smoke-uncond
  log_every: 10
  checkpoint_every: 20
data:
  dataset: datasets/highway_e2e_smoke
  dataset_preset: smoke
model:
  # additive: adaLN-Zero's zero-initialised gates learn too slowly to show a falling loss in 40 tiny steps
  conditioning: additive
  dim: 32
  encoder_depth: 1
  head_depth: 1
  heads: 2
loss:
  unconditional: true
optim:
  steps: 40
  batch_size: 16
  warmup_steps: 5
eval:
  every: 20
  num_steps: 4
