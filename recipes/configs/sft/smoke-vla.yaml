# A tiny SmolVLA (LeRobot's VLA, random weights, ~0.2 M parameters; dial_trl/policy/vla.py) on the smoke benchmark:
# intent-conditioned SFT end to end on CPU, offline. The tiny VLM config and tokenizer are written to
# datasets/tiny_smolvlm on first use (dial_trl.policy.vla.write_tiny_smolvlm). Tests and docs/vla.md.
run:
  exp_name: smoke-vla
  log_every: 10
  checkpoint_every: 20
data:
  dataset: datasets/highway_e2e_smoke
  dataset_preset: smoke
model:
  policy: smolvla
  vla:
    vlm: datasets/tiny_smolvlm
    build_tiny: true
optim:
  steps: 40
  batch_size: 16
  warmup_steps: 5
eval:
  every: 20
  num_steps: 4
