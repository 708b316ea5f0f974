# WOD-E2E at scale (not in DIAL; DIAL §4.1 uses a pretrained VLA): the three front cameras through a frozen
# SigLIP vision tower (transformers; the [vision] extra), its patch tokens pooled to a 4 x 4 grid per camera. The
# weights are a local save_pretrained directory (docs/backbones.md); set it with --model.encoder.weights.
data:
  dataset: datasets/wod_e2e/train
  image_keys: [observation.images.front_left, observation.images.front, observation.images.front_right]
model:
  encoder:
    backend: hf:siglip_vision_model
    weights: weights/siglip-base-patch16-224
    mode: frozen
    grid: 4
