# WOD-E2E at scale (not in DIAL; DIAL §4.1 uses a pretrained VLA): a converted WOD-E2E dataset
# (tools/convert_wod_e2e.py) with the three front cameras, each through an ImageNet ResNet-18 whose last stage
# trains. The weights are a local state-dict file (docs/backbones.md); set its path with --model.encoder.weights.
data:
  dataset: datasets/wod_e2e/train
  image_keys: [observation.images.front_left, observation.images.front, observation.images.front_right]
model:
  encoder:
    backend: torchvision:resnet18
    weights: weights/resnet18.pth
    mode: last_k
    last_k: 1
    grid: 4
