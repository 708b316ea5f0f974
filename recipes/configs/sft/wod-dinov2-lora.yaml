# WOD-E2E at scale (not in DIAL; DIAL §4.1 uses a pretrained VLA): the three front cameras through DINOv2
# (transformers; the [vision] extra) with rank-8 LoRA adapters on its attention projections, gradient
# checkpointing on. The weights are a local save_pretrained directory (docs/backbones.md).
data:
  dataset: datasets/wod_e2e/train
  image_keys: [observation.images.front_left, observation.images.front, observation.images.front_right]
model:
  encoder:
    backend: hf:dinov2
    weights: weights/dinov2-small
    mode: lora
    lora_rank: 8
    grad_checkpointing: true
    grid: 4
