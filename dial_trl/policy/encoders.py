"""Image encoders for the scene prefix: one camera image → a grid of tokens at the flow head's width.

DIAL §4.1 builds on a large pretrained vision-language backbone; the embedded benchmark trains a small CNN from
scratch so that two CPU cores suffice. An :class:`ImageEncoderSpec` names which one a :class:`SceneEncoder` uses
for every camera, and travels in checkpoints (``model_config["image_encoder"]``), so a checkpoint rebuilds with no
network access:

- ``tiny_cnn`` (the default): :class:`ImageTokenizer`, ~3 M multiply-adds per 64 × 64 image;
- ``torchvision:<name>``: a torchvision classification backbone (``resnet18``, ``resnet50``, ``efficientnet_b0``,
  ``regnet_y_400mf``, ``convnext_tiny``, … any ``torchvision.models.get_model`` name of the ResNet, RegNet or
  ``.features`` families) with its classifier removed: its last feature map, pooled to a ``grid × grid`` token grid
  and projected to the head's width by a 1 × 1 convolution, after ImageNet input normalisation.

Weights are **local files only** (``weights``: a path to a state dict saved with ``torch.save(model.state_dict())``;
empty: random initialisation). A hub or torchvision weights name is refused with how to download it first: nothing
is fetched at run time. ``mode``: ``trainable`` (everything learns), ``frozen`` (the backbone's parameters never
change and it stays in eval mode — BatchNorm statistics frozen too; the projection and positions still learn), or
``last_k`` (frozen but for the backbone's last ``last_k`` stages). Not in DIAL: the paper does not describe its
encoder's training mode.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import nn

#: Encoder training modes (module doc).
ENCODER_MODES = ("trainable", "frozen", "last_k")
#: ImageNet statistics torchvision backbones were trained with.
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclasses.dataclass(frozen=True)
class ImageEncoderSpec:
    """Which image encoder a scene encoder builds per camera (module doc)."""

    backend: str = "tiny_cnn"
    weights: str = ""
    mode: str = "trainable"
    last_k: int = 1
    grid: int = 4

    def __post_init__(self) -> None:
        if self.backend != "tiny_cnn" and not self.backend.startswith("torchvision:"):
            raise ValueError(
                f"image encoder backend {self.backend!r}: one of 'tiny_cnn' or 'torchvision:<model name>' "
                "(e.g. torchvision:resnet18)"
            )
        if self.mode not in ENCODER_MODES:
            raise ValueError(f"image encoder mode {self.mode!r}: one of {ENCODER_MODES}")
        if self.grid < 1 or self.last_k < 1:
            raise ValueError(f"image encoder grid and last_k must be >= 1, got {self.grid} and {self.last_k}")
        if self.backend == "tiny_cnn" and self.weights:
            raise ValueError("the tiny_cnn encoder trains from scratch: it takes no weights file")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any] | None) -> ImageEncoderSpec:
        return cls(**dict(data or {}))


class ImageTokenizer(nn.Module):
    """Patchify (4 × 4, stride 4) then two strided convs → a ``grid × grid`` grid of tokens; any input size works
    (adaptive pooling). Cheap on purpose: ~3 M multiply-adds per 64 × 64 image, so 2 CPU cores can train it."""

    def __init__(self, dim: int, channels: tuple[int, int] = (32, 64), grid: int = 4):
        super().__init__()
        c1, c2 = channels
        self.net = nn.Sequential(
            nn.Conv2d(3, c1, 4, stride=4),
            nn.GroupNorm(8, c1),
            nn.SiLU(),
            nn.Conv2d(c1, c2, 3, stride=2, padding=1),
            nn.GroupNorm(8, c2),
            nn.SiLU(),
            nn.Conv2d(c2, dim, 3, stride=2, padding=1),
            nn.AdaptiveAvgPool2d(grid),
        )
        self.pos = nn.Parameter(torch.randn(grid * grid, dim) * 0.02)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        if image.dtype == torch.uint8:
            image = image.float() / 255.0
        return self.net(image).flatten(2).transpose(1, 2) + self.pos


def _trunk(model: nn.Module, name: str) -> nn.Sequential:
    """The backbone up to its last feature map, as stages (the last ``last_k`` can be unfrozen)."""
    if all(hasattr(model, a) for a in ("conv1", "layer4", "fc")):  # ResNet, ResNeXt, wide ResNet
        stem = nn.Sequential(model.conv1, model.bn1, model.relu, model.maxpool)
        return nn.Sequential(stem, model.layer1, model.layer2, model.layer3, model.layer4)
    if hasattr(model, "stem") and hasattr(model, "trunk_output"):  # RegNet
        return nn.Sequential(model.stem, *model.trunk_output.children())
    if isinstance(getattr(model, "features", None), nn.Sequential):  # EfficientNet, MobileNet, ConvNeXt, VGG, …
        return nn.Sequential(*model.features.children())
    raise ValueError(
        f"torchvision:{name}: no known feature trunk (ResNet, RegNet or a .features backbone such as "
        "EfficientNet, MobileNet, ConvNeXt)"
    )


class BackboneTokenizer(nn.Module):
    """A pretrained backbone's last feature map → ``grid × grid`` tokens of width ``dim`` (module doc)."""

    def __init__(self, trunk: nn.Sequential, channels: int, dim: int, *, grid: int, mode: str, last_k: int):
        super().__init__()
        self.trunk = trunk
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        self.pool = nn.AdaptiveAvgPool2d(grid)
        self.proj = nn.Conv2d(channels, dim, 1)
        self.pos = nn.Parameter(torch.randn(grid * grid, dim) * 0.02)
        self.mode = mode
        self.frozen_stages = len(trunk) if mode == "frozen" else len(trunk) - last_k if mode == "last_k" else 0
        if mode == "last_k" and not 1 <= last_k <= len(trunk):
            raise ValueError(f"last_k {last_k}: this backbone has {len(trunk)} stages")
        for stage in list(trunk.children())[: self.frozen_stages]:
            stage.requires_grad_(False)

    def train(self, mode: bool = True) -> BackboneTokenizer:
        super().train(mode)
        for stage in list(self.trunk.children())[: self.frozen_stages]:
            stage.eval()  # frozen stages keep their BatchNorm statistics
        return self

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        x = image.float() / 255.0 if image.dtype == torch.uint8 else image.float()
        x = (x - self.mean) / self.std
        return self.proj(self.pool(self.trunk(x))).flatten(2).transpose(1, 2) + self.pos


def _load_local_weights(model: nn.Module, weights: str, name: str) -> None:
    path = Path(weights).expanduser()
    if not path.is_file():
        raise ValueError(
            f"torchvision:{name} weights {weights!r} is not a local file; nothing is downloaded at run time. Save "
            f"them once where there is a network, e.g. torch.save(torchvision.models.get_model({name!r}, "
            "weights='DEFAULT').state_dict(), 'weights.pth'), and pass that path"
        )
    state = torch.load(path, map_location="cpu", weights_only=True)
    if isinstance(state, Mapping) and "state_dict" in state:
        state = state["state_dict"]
    missing, unexpected = model.load_state_dict(state, strict=False)
    if missing:
        raise ValueError(f"{path}: not a torchvision:{name} state dict (missing {list(missing)[:3]} …)")
    del unexpected  # a classifier head of another class count is never used


def make_image_encoder(spec: ImageEncoderSpec, dim: int) -> nn.Module:
    """The module mapping one camera's images ``uint8 [B, 3, H, W]`` (or floats in [0, 1]) to tokens
    ``[B, grid², dim]`` that ``spec`` names (module doc)."""
    if spec.backend == "tiny_cnn":
        encoder = ImageTokenizer(dim, grid=spec.grid)
        if spec.mode != "trainable":
            encoder.net.requires_grad_(False)  # positions stay trainable, as a backbone's projection does
        return encoder
    import torchvision

    name = spec.backend.removeprefix("torchvision:")
    try:
        model = torchvision.models.get_model(name, weights=None)
    except ValueError as err:
        raise ValueError(f"torchvision:{name}: {err}") from None
    if spec.weights:
        _load_local_weights(model, spec.weights, name)
    trunk = _trunk(model, name)
    with torch.no_grad():
        channels = trunk.eval()(torch.zeros(1, 3, 64, 64)).shape[1]
    trunk.train()
    return BackboneTokenizer(trunk, channels, dim, grid=spec.grid, mode=spec.mode, last_k=spec.last_k)
