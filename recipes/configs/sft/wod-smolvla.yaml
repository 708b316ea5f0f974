# WOD-E2E with LeRobot's SmolVLA as the policy (DIAL §4.1 fine-tunes a VLA with a flow-matching action expert; its
# backbone is not public): the three front cameras through SmolVLM's vision tower, the routing command as the
# prompt, the intent embedded in the action expert's suffix (dial_trl/policy/vla.py). A GPU job: docs/vla.md gives
# the directories to prepare (a SmolVLM2 save_pretrained directory and a SmolVLA policy directory, both local) and
# the memory it needs. SmolVLA's own fine-tuning settings: AdamW 1e-4, betas (0.9, 0.95), clip 10.
run:
  exp_name: wod-smolvla
  device: cuda
data:
  dataset: datasets/wod_e2e/train
  image_keys: [observation.images.front_left, observation.images.front, observation.images.front_right]
model:
  policy: smolvla
  vla:
    vlm: weights/SmolVLM2-500M-Video-Instruct
    weights: weights/smolvla_base
    mode: expert
precision: bf16
optim:
  steps: 30000
  batch_size: 64
  lr: 1.0e-4
  betas: [0.9, 0.95]
  weight_decay: 1.0e-10
  grad_clip: 10.0
  warmup_steps: 1000
