"""Image encoders for the scene prefix: one camera image → a grid of tokens at the flow head's width.

DIAL §4.1 builds on a large pretrained vision-language backbone; the embedded benchmark trains a small CNN from
scratch so that two CPU cores suffice. An :class:`ImageEncoderSpec` names which one a :class:`SceneEncoder` uses
for every camera, and travels in checkpoints (``model_config["image_encoder"]``), so a checkpoint rebuilds with no
network access:

- ``tiny_cnn`` (the default): :class:`ImageTokenizer`, ~3 M multiply-adds per 64 × 64 image;
- ``torchvision:<name>``: a torchvision classification backbone (``resnet18``, ``resnet50``, ``efficientnet_b0``,
  ``regnet_y_400mf``, ``convnext_tiny``, … any ``torchvision.models.get_model`` name of the ResNet, RegNet or
  ``.features`` families) with its classifier removed: its last feature map, pooled to a ``grid × grid`` token grid
  and projected to the head's width by a 1 × 1 convolution, after ImageNet input normalisation;
- ``timm:<name>`` (the ``[vision]`` extra): any ``timm.create_model`` name, its ``forward_features`` output — a
  feature map (CNNs) or a token sequence (ViTs, prefix tokens dropped, the patch grid restored) — pooled to the
  grid and projected likewise, after the model's own input normalisation; ViTs get images resized to their
  ``img_size``;
- ``hf:<model type>`` (the ``[vision]`` extra): a Hugging Face transformers vision model, e.g. ``hf:dinov2`` or
  ``hf:siglip_vision_model`` (any ``AutoConfig.for_model`` type whose ``AutoModel`` returns
  ``last_hidden_state``); with ``weights`` a local ``save_pretrained`` directory, otherwise built from its config.
  Images are resized to the config's ``image_size``; SigLIP's own pooling head is left out (its patch tokens are
  used).

``config`` holds backbone overrides as a JSON object or a mapping (timm: ``create_model`` keyword arguments; hf:
config fields), e.g. ``'{"depth": 2, "embed_dim": 32}'``; ``image_mean`` / ``image_std`` in it replace the input
normalisation.

Weights are **local files only** (``weights``: a state dict saved with ``torch.save(model.state_dict())`` for
torchvision and timm, a ``save_pretrained`` directory for hf; empty: random initialisation). A hub or torchvision
weights name is refused with how to download it first: nothing is fetched at run time. ``mode``: ``trainable``
(everything learns), ``frozen`` (the backbone's parameters never change and it stays in eval mode — BatchNorm
statistics frozen too; the projection and positions still learn), ``last_k`` (frozen but for the backbone's last
``last_k`` stages or transformer blocks), or ``lora`` (timm and hf: the backbone frozen, low-rank adapters of rank
``lora_rank`` (peft) on its linear layers named in ``lora_targets``). ``grad_checkpointing`` recomputes a
trainable timm or hf backbone's activations in the backward pass instead of storing them. ``cache_dir`` (frozen
backbones only) keeps each frame's pooled backbone features on disk, keyed by the weights and the image bytes, so
SFT, GRPO rollouts, replays and evaluation encode a frame once (:mod:`dial_trl.policy.feature_cache`). Not in DIAL:
the paper does not describe its encoder's training mode.
"""

from __future__ import annotations

import dataclasses
import json
import math
import warnings
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import torch
from torch import nn

from dial_trl.policy.feature_cache import FrozenFeatureCache, weights_key

#: Encoder backends: the name, or its prefix before the model name (module doc).
ENCODER_BACKENDS = ("tiny_cnn", "torchvision:", "timm:", "hf:")
#: Encoder training modes (module doc).
ENCODER_MODES = ("trainable", "frozen", "last_k", "lora")
#: Linear layers LoRA adapts by default: the attention projections of timm ViTs and transformers models.
LORA_TARGETS = "qkv,query,key,value,q_proj,k_proj,v_proj"
#: The optional extra the timm and hf backends need.
VISION_EXTRA = "pip install 'dial-trl[vision]' (timm, transformers, peft)"
#: Config keys never accepted in an encoder spec, from a checkpoint or a command line: each loads code, unpickles,
#: names a file or reaches a network when timm or transformers reads it.
UNSAFE_CONFIG_KEYS = frozenset(
    {
        "trust_remote_code",
        "weights_only",
        "use_safetensors",
        "local_files_only",
        "auto_map",
        "revision",
        "code_revision",
        "token",
        "use_auth_token",
        "cache_dir",
        "subfolder",
        "from_tf",
        "from_flax",
        "pretrained_model_name_or_path",
        "_name_or_path",
        "name_or_path",
        "pretrained",
        "pretrained_cfg",
        "pretrained_cfg_overlay",
        "checkpoint_path",
        "state_dict",
        "device_map",
        "offload_folder",
        "quantization_config",
    }
)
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
    config: str = ""
    lora_rank: int = 8
    lora_targets: str = LORA_TARGETS
    grad_checkpointing: bool = False
    cache_dir: str = ""

    def __post_init__(self) -> None:
        if isinstance(self.config, Mapping):  # given as a mapping (a recipe's config): kept as canonical JSON
            object.__setattr__(self, "config", json.dumps(dict(self.config), sort_keys=True) if self.config else "")
        name = self.backend.split(":", 1)[1] if ":" in self.backend else ""
        if self.backend != "tiny_cnn" and (not self.backend.startswith(ENCODER_BACKENDS[1:]) or not name):
            raise ValueError(
                f"image encoder backend {self.backend!r}: one of 'tiny_cnn', 'torchvision:<model name>' (e.g. "
                "torchvision:resnet18), 'timm:<model name>' or 'hf:<model type>' (e.g. hf:dinov2)"
            )
        if self.mode not in ENCODER_MODES:
            raise ValueError(f"image encoder mode {self.mode!r}: one of {ENCODER_MODES}")
        if self.grid < 1 or self.last_k < 1 or self.lora_rank < 1:
            raise ValueError(
                f"image encoder grid, last_k and lora_rank must be >= 1, got {self.grid}, {self.last_k} and "
                f"{self.lora_rank}"
            )
        if self.backend == "tiny_cnn" and (self.weights or self.config or self.mode in ("lora", "last_k")):
            raise ValueError(
                "the tiny_cnn encoder trains from scratch: no weights file, config overrides, lora or last_k"
            )
        if self.mode == "lora" and not self.backend.startswith(("timm:", "hf:")):
            raise ValueError("mode 'lora' adapts timm and hf backbones (peft); use frozen or last_k here")
        if self.grad_checkpointing and not self.backend.startswith(("timm:", "hf:")):
            raise ValueError("grad_checkpointing applies to timm and hf backbones")
        if self.cache_dir and (self.backend == "tiny_cnn" or self.mode != "frozen"):
            raise ValueError(
                "a feature cache (cache_dir) holds a frozen backbone's features: it needs a torchvision, timm or hf "
                f"backend in mode 'frozen' (got {self.backend!r} in mode {self.mode!r})"
            )
        self._check_config(self.overrides())  # a config that is no JSON object, or not plain data, is refused here

    def overrides(self) -> dict[str, Any]:
        """``config`` as a dict (module doc)."""
        if not self.config.strip():
            return {}
        try:
            data = json.loads(self.config)
        except json.JSONDecodeError as err:
            raise ValueError(f"image encoder config {self.config!r} is not JSON: {err.msg}") from None
        if not isinstance(data, dict):
            raise ValueError(f"image encoder config {self.config!r} must be a JSON object of overrides")
        return data

    def _check_config(self, overrides: dict[str, Any]) -> None:
        """Backbone overrides are plain settings (numbers, booleans, short names, lists of them) under keys that
        load nothing: never code (``trust_remote_code``), pickles (``weights_only``), files, paths or hub names
        (:data:`UNSAFE_CONFIG_KEYS`). hf keys must also be fields of the model type's config (checked when it is
        built); torchvision backbones take none."""
        if not overrides:
            return
        if self.backend.startswith("torchvision:"):
            raise ValueError(
                f"torchvision backbones take no config overrides (got {sorted(overrides)}); their input "
                "normalisation is ImageNet's"
            )
        unsafe = sorted(set(overrides) & UNSAFE_CONFIG_KEYS)
        if unsafe:
            raise ValueError(
                f"image encoder config keys {unsafe} are refused: they would load code, unpickle or read files "
                "(weights come from --model.encoder.weights only)"
            )

        def plain(v: Any) -> bool:
            if isinstance(v, bool | int | float) or v is None:
                return True
            if isinstance(v, str):
                return len(v) <= 64 and not any(c in v for c in "/\\:")
            return isinstance(v, list) and all(plain(x) for x in v)

        bad = sorted(k for k, v in overrides.items() if not plain(v))
        if bad:
            raise ValueError(
                f"image encoder config {bad}: values are numbers, booleans, short names or lists of them (no "
                "paths, mappings or code)"
            )

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any] | None) -> ImageEncoderSpec:
        return cls(**dict(data or {}))


def unit_float_image(image: torch.Tensor) -> torch.Tensor:
    """A camera image as float32 in [0, 1]: ``uint8`` 0–255 is divided by 255, a float image must already be in
    [0, 1] (a float 0–255 image, or one normalised with a mean and std, would give the backbone inputs 255× too large
    or shifted: refused with a :class:`ValueError`); any other dtype is refused."""
    if image.dtype == torch.uint8:
        return image.float() / 255.0
    if not image.is_floating_point():
        raise ValueError(f"camera images are uint8 0-255 or float in [0, 1], got dtype {image.dtype}")
    if image.numel() and (float(image.min()) < -1e-3 or float(image.max()) > 1.0 + 1e-3):
        raise ValueError(
            f"a float camera image must lie in [0, 1], got values in [{float(image.min()):.3g}, "
            f"{float(image.max()):.3g}]: pass uint8 0-255 images, or divide by 255 (the encoder normalises itself)"
        )
    return image.float()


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
        return self.net(unit_float_image(image)).flatten(2).transpose(1, 2) + self.pos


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


class _CachedFeatures:
    """The frozen part of a backbone tokenizer (normalise, backbone, pool: :meth:`pooled`) served from a
    :class:`FrozenFeatureCache` when one is set (:meth:`use_cache`); the projection and positions run after it."""

    cache: FrozenFeatureCache | None = None
    _namespace: str | None = None

    _spec_settings: tuple[Any, ...] = ()

    def use_cache(self, root: str | Path | None, spec_settings: tuple[Any, ...] = ()) -> None:
        """Serve :meth:`pooled` from a cache under ``root`` (None: no cache); ``spec_settings``: what the encoder's
        spec adds to the features' identity (its backend and config overrides), part of the namespace."""
        self.cache = FrozenFeatureCache(root) if root else None
        self._spec_settings = tuple(spec_settings)
        self._namespace = None

    def cache_namespace(self) -> str:
        """The hash of the frozen weights and the settings that shape the features (recomputed after a load)."""
        if self._namespace is None:
            net = self.feature_net()
            named = [*net.named_parameters(), *net.named_buffers()]
            extra = (*self.feature_settings(), *self._spec_settings)
            self._namespace = weights_key(named, type(net).__name__, *extra)
        return self._namespace

    def features(self, image: torch.Tensor) -> torch.Tensor:
        if self.cache is None:
            return self.pooled(image)
        return self.cache.features(image, self.pooled, self.cache_namespace())


def _forget_namespace(module: nn.Module, _incompatible: Any) -> None:
    module._namespace = None  # new weights: a new cache namespace


class BackboneTokenizer(_CachedFeatures, nn.Module):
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
        self.register_load_state_dict_post_hook(_forget_namespace)
        self.train()  # frozen stages in eval mode from the start, not from the first train() call

    def feature_net(self) -> nn.Module:
        return self.trunk

    def feature_settings(self) -> tuple[Any, ...]:
        return (self.mean.tolist(), self.std.tolist(), self.pool.output_size)

    def train(self, mode: bool = True) -> BackboneTokenizer:
        super().train(mode)
        for stage in list(self.trunk.children())[: self.frozen_stages]:
            stage.eval()  # frozen stages keep their BatchNorm statistics
        return self

    def pooled(self, image: torch.Tensor) -> torch.Tensor:
        x = unit_float_image(image)
        x = (x - self.mean) / self.std
        return self.pool(self.trunk(x))

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return self.proj(self.features(image)).flatten(2).transpose(1, 2) + self.pos


#: Parameter-name prefixes of a classification backbone's head, which the trunk never uses: a weights file may
#: hold a head of another class count (or none), and the model's own head need not be in it.
HEAD_PREFIXES = ("fc.", "classifier.", "head.", "heads.", "head_dist.")


def _load_local_weights(model: nn.Module, weights: str, name: str, *, hint: str = "") -> None:
    """Load a local state-dict file into ``model`` (``name``: ``torchvision:<name>`` or ``timm:<name>``) strictly:
    every parameter and buffer of the trunk must be in the file with its shape and nothing else may be (resnet34
    weights into a resnet18 would otherwise load their shared layers and drop the rest); only the classifier head
    (:data:`HEAD_PREFIXES`) may differ. A name that is no file is refused with how to save the weights first; a file
    that is no state dict, or one of another architecture, is a one-line :class:`ValueError`."""
    path = Path(weights).expanduser()
    if not path.is_file():
        hint = hint or f"torchvision.models.get_model({name.split(':', 1)[1]!r}, weights='DEFAULT')"
        raise ValueError(
            f"{name} weights {weights!r} is not a local file; nothing is downloaded at run time. Save them once "
            f"where there is a network, e.g. torch.save({hint}.state_dict(), 'weights.pth'), and pass that path"
        )
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # truncated, empty, text, or a pickle of objects (refused by weights_only)
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise ValueError(f"{path}: not a state dict saved with torch.save ({first[:200]})") from None
    if isinstance(state, Mapping) and "state_dict" in state:
        state = state["state_dict"]
    if not isinstance(state, Mapping) or not all(torch.is_tensor(v) for v in state.values()):
        raise ValueError(f"{path}: not a state dict (a mapping of parameter names to tensors)")
    own = model.state_dict()
    trunk = {k: v for k, v in state.items() if not k.startswith(HEAD_PREFIXES)}
    missing = [k for k in own if not k.startswith(HEAD_PREFIXES) and k not in trunk]
    unexpected = [k for k in trunk if k not in own]
    shapes = [
        f"{k} {tuple(v.shape)} (model {tuple(own[k].shape)})"
        for k, v in trunk.items()
        if k in own and v.shape != own[k].shape
    ]
    if missing or unexpected or shapes:
        found = (
            [f"missing {missing[:3]}"] * bool(missing)
            + [f"unexpected {unexpected[:3]}"] * bool(unexpected)
            + [f"other shapes {shapes[:2]}"] * bool(shapes)
        )
        raise ValueError(f"{path}: not a {name} state dict ({'; '.join(found)})")
    model.load_state_dict(trunk, strict=False)  # only the head, deliberately left out, is missing


def _warn_random_frozen(spec: ImageEncoderSpec) -> None:
    """A backbone kept (partly) frozen with no weights file stays a random network: almost surely a mistake."""
    if spec.mode != "trainable" and not spec.weights:
        warnings.warn(
            f"image encoder {spec.backend} in mode {spec.mode!r} has no weights file: its frozen parameters stay "
            "randomly initialised for the whole training. Pass --model.encoder.weights (a local file), or mode "
            "trainable",
            RandomBackboneWarning,
            stacklevel=3,
        )


class RandomBackboneWarning(UserWarning):
    """A frozen, last-k or LoRA backbone built with random weights (no weights file)."""


def make_image_encoder(spec: ImageEncoderSpec, dim: int) -> nn.Module:
    """The module mapping one camera's images ``uint8 [B, 3, H, W]`` (or floats in [0, 1]) to tokens
    ``[B, grid², dim]`` that ``spec`` names (module doc)."""
    if spec.backend == "tiny_cnn":
        encoder = ImageTokenizer(dim, grid=spec.grid)
        if spec.mode != "trainable":
            encoder.net.requires_grad_(False)  # positions stay trainable, as a backbone's projection does
        return encoder
    _warn_random_frozen(spec)
    if spec.backend.startswith(("timm:", "hf:")):
        encoder = _external_encoder(spec, dim)
        encoder.use_cache(spec.cache_dir or None, (spec.backend, spec.config))
        return encoder
    import torchvision

    name = spec.backend.removeprefix("torchvision:")
    try:
        model = torchvision.models.get_model(name, weights=None)
    except ValueError as err:
        raise ValueError(f"torchvision:{name}: {err}") from None
    if spec.weights:
        _load_local_weights(model, spec.weights, f"torchvision:{name}")
    trunk = _trunk(model, name)
    with torch.no_grad():
        channels = trunk.eval()(torch.zeros(1, 3, 64, 64)).shape[1]
    trunk.train()
    encoder = BackboneTokenizer(trunk, channels, dim, grid=spec.grid, mode=spec.mode, last_k=spec.last_k)
    encoder.use_cache(spec.cache_dir or None, (spec.backend, spec.config))
    return encoder


# --- timm and Hugging Face transformers backbones (the [vision] extra) -------------------------------------------


class TokenBackbone(_CachedFeatures, nn.Module):
    """A timm or transformers backbone → ``grid × grid`` tokens of width ``dim`` (module doc).

    ``features`` maps the normalised image to the backbone's output: a feature map ``[B, C, h, w]`` or a token
    sequence ``[B, prefix + s², C]`` (its first ``prefix`` tokens — CLS, registers — are dropped and the ``s × s``
    patch grid restored). Either is pooled to the grid and projected by a 1 × 1 convolution."""

    def __init__(
        self,
        backbone: nn.Module,
        features: Callable[[nn.Module, torch.Tensor], torch.Tensor],
        dim: int,
        *,
        grid: int,
        mean: tuple[float, ...],
        std: tuple[float, ...],
        image_size: tuple[int, int] | None,
        prefix_tokens: int,
    ):
        super().__init__()
        self.backbone = backbone
        self._features = features
        self.register_buffer("mean", torch.tensor(mean, dtype=torch.float32).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(std, dtype=torch.float32).view(1, 3, 1, 1), persistent=False)
        self.image_size = image_size
        self.prefix_tokens = prefix_tokens
        backbone.eval()  # the shape probes below must not move BatchNorm statistics (train() at the end restores)
        with torch.no_grad():
            probe = self._grid(torch.zeros(1, 3, *(image_size or (64, 64))))
        self.pool = nn.AdaptiveAvgPool2d(grid)
        self.proj = nn.Conv2d(probe.shape[1], dim, 1)
        self.pos = nn.Parameter(torch.randn(grid * grid, dim) * 0.02)
        self._freeze_unused(image_size or (64, 64))
        self.register_load_state_dict_post_hook(_forget_namespace)
        self.train()  # frozen parts in eval mode from the start, not from the first train() call

    def feature_net(self) -> nn.Module:
        return self.backbone

    def feature_settings(self) -> tuple[Any, ...]:
        return (self.mean.tolist(), self.std.tolist(), self.image_size, self.prefix_tokens, self.pool.output_size)

    def _freeze_unused(self, size: tuple[int, int]) -> None:
        """Freeze trainable backbone parameters an image never reaches (e.g. DINOv2's mask token): DDP needs a
        gradient for every trainable parameter."""
        trainable = [(n, p) for n, p in self.backbone.named_parameters() if p.requires_grad]
        if not trainable:
            return
        out = self._grid(torch.zeros(1, 3, *size)).sum()
        grads = torch.autograd.grad(out, [p for _, p in trainable], allow_unused=True)
        for (_, p), g in zip(trainable, grads, strict=True):
            if g is None:
                p.requires_grad_(False)

    def _grid(self, x: torch.Tensor) -> torch.Tensor:
        f = self._features(self.backbone, x)
        if f.dim() == 4:
            return f
        tokens = f[:, self.prefix_tokens :]
        side = math.isqrt(tokens.shape[1])
        if side * side != tokens.shape[1]:
            raise ValueError(f"the backbone returned {tokens.shape[1]} patch tokens: not a square grid")
        return tokens.transpose(1, 2).reshape(f.shape[0], f.shape[-1], side, side)

    def train(self, mode: bool = True) -> TokenBackbone:
        super().train(mode)
        if mode:
            _eval_frozen(self.backbone)  # frozen parts keep BatchNorm statistics and run without dropout
        return self

    def pooled(self, image: torch.Tensor) -> torch.Tensor:
        x = unit_float_image(image)
        if self.image_size is not None and tuple(x.shape[-2:]) != tuple(self.image_size):
            x = nn.functional.interpolate(x, size=self.image_size, mode="bilinear", align_corners=False)
        x = (x - self.mean) / self.std
        return self.pool(self._grid(x))

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return self.proj(self.features(image)).flatten(2).transpose(1, 2) + self.pos


def _eval_frozen(module: nn.Module) -> None:
    """Eval mode for every submodule that holds parameters and none trainable (itself and below)."""
    for m in module.modules():
        params = list(m.parameters())
        if params and not any(p.requires_grad for p in params):
            m.eval()


def _blocks(model: nn.Module) -> list[nn.Module]:
    """The backbone's stages or transformer blocks, in order (for ``last_k``)."""
    for path in ("encoder.layer", "encoder.layers", "vision_model.encoder.layers", "blocks", "stages", "layers"):
        m: Any = model
        for part in path.split("."):
            m = getattr(m, part, None)
        if isinstance(m, nn.Module) and len(list(m.children())) > 0:
            return list(m.children())
    stages = [m for n, m in model.named_children() if n.startswith("layer") and n[5:].isdigit()]  # ResNets
    if stages:
        return stages
    raise ValueError("mode last_k needs a backbone with a list of blocks or stages; use frozen, lora or trainable")


def _set_mode(backbone: nn.Module, spec: ImageEncoderSpec) -> nn.Module:
    """Freeze what ``spec.mode`` freezes; under lora, add the adapters (peft) and train only them."""
    if spec.mode == "trainable":
        return backbone
    backbone.requires_grad_(False)
    if spec.mode == "last_k":
        blocks = _blocks(backbone)
        if spec.last_k > len(blocks):
            raise ValueError(f"last_k {spec.last_k}: this backbone has {len(blocks)} blocks")
        for block in blocks[-spec.last_k :]:
            block.requires_grad_(True)
    elif spec.mode == "lora":
        backbone = inject_lora(_vision_import("peft", spec), backbone, spec.lora_rank, spec.lora_targets, spec.backend)
    return backbone


def inject_lora(peft: Any, module: nn.Module, rank: int, targets: str, what: str) -> nn.Module:
    """Rank-``rank`` LoRA adapters (peft, alpha = rank, no dropout) on the linear layers of ``module`` named in the
    comma-separated ``targets``; afterwards only the adapters of ``module`` train. Targets that name no linear layer
    of ``module`` (``what``, for the message) are a :class:`ValueError` listing the ones it has."""
    wanted = [t.strip() for t in targets.split(",") if t.strip()]
    linear = {n.rsplit(".", 1)[-1] for n, m in module.named_modules() if isinstance(m, nn.Linear)}
    chosen = [t for t in wanted if t in linear]
    if not chosen:
        raise ValueError(f"lora_targets {targets!r} name no linear layer of {what}; it has {sorted(linear)}")
    config = peft.LoraConfig(r=rank, lora_alpha=rank, target_modules=chosen, lora_dropout=0.0)
    module = peft.inject_adapter_in_model(config, module)
    for name, p in module.named_parameters():
        p.requires_grad_("lora_" in name)
    return module


def _vision_import(name: str, spec: ImageEncoderSpec) -> Any:
    import importlib

    try:
        return importlib.import_module(name)
    except ImportError:
        raise ValueError(f"image encoder {spec.backend} (mode {spec.mode}) needs {name}: {VISION_EXTRA}") from None


def _hf_from_directory(transformers: Any, name: str, weights: str, overrides: dict[str, Any]) -> nn.Module:
    """A transformers model from a local ``save_pretrained`` directory that runs none of its code: its config read
    with ``trust_remote_code=False`` (a config whose ``auto_map`` names code of its own is refused), its weights from
    ``model.safetensors`` only (a pickled ``pytorch_model.bin`` is refused)."""
    path = Path(weights).expanduser()
    if not (path / "config.json").is_file():
        raise ValueError(
            f"hf:{name} weights {weights!r} is not a local save_pretrained directory; nothing is downloaded "
            "at run time. Save it once where there is a network, e.g. "
            "transformers.AutoModel.from_pretrained('<hub name>').save_pretrained('<dir>'), and pass that directory"
        )
    if not any(path.glob("*.safetensors")):
        raise ValueError(
            f"hf:{name} weights {weights!r} hold no .safetensors file: pickled weights (pytorch_model.bin) are "
            "never loaded; save the model with save_pretrained(dir, safe_serialization=True)"
        )
    try:
        config = transformers.AutoConfig.from_pretrained(str(path), local_files_only=True, trust_remote_code=False)
        if getattr(config, "auto_map", None):
            raise ValueError(f"its config.json names code of its own (auto_map {sorted(config.auto_map)})")
        for key, value in overrides.items():
            setattr(config, key, value)
        return transformers.AutoModel.from_pretrained(
            str(path), config=config, local_files_only=True, trust_remote_code=False, use_safetensors=True
        )
    except (OSError, ValueError, KeyError) as err:
        first = " ".join(str(err).split())[:300]
        raise ValueError(f"hf:{name} weights {weights!r}: not loaded ({first})") from None


def _external_encoder(spec: ImageEncoderSpec, dim: int) -> TokenBackbone:
    overrides = spec.overrides()
    mean = tuple(overrides.pop("image_mean", ())) or None
    std = tuple(overrides.pop("image_std", ())) or None
    kind, name = spec.backend.split(":", 1)
    if kind == "timm":
        timm = _vision_import("timm", spec)
        try:
            model = timm.create_model(name, pretrained=False, num_classes=0, **overrides)
        except (RuntimeError, TypeError, ValueError) as err:  # timm: unknown model or argument
            raise ValueError(f"timm:{name}: {' '.join(str(err).split())}") from None
        if spec.weights:
            _load_local_weights(
                model, spec.weights, f"timm:{name}", hint=f"timm.create_model({name!r}, pretrained=True)"
            )
        if spec.grad_checkpointing:
            model.set_grad_checkpointing(True)
        cfg = getattr(model, "pretrained_cfg", {}) or {}
        img = getattr(getattr(model, "patch_embed", None), "img_size", None)
        model = _set_mode(model, spec)
        return TokenBackbone(
            model,
            lambda m, x: m.forward_features(x),
            dim,
            grid=spec.grid,
            mean=mean or tuple(cfg.get("mean", IMAGENET_MEAN)),
            std=std or tuple(cfg.get("std", IMAGENET_STD)),
            image_size=tuple(img) if img is not None else None,
            prefix_tokens=int(getattr(model, "num_prefix_tokens", 0)),
        )
    transformers = _vision_import("transformers", spec)
    if name.startswith("siglip"):
        overrides.setdefault("vision_use_head", False)  # its pooling head: the patch tokens are used instead
    try:
        fields = set(transformers.AutoConfig.for_model(name).to_dict())
    except ValueError as err:
        raise ValueError(f"hf:{name}: {' '.join(str(err).split())}") from None
    unknown = sorted(set(overrides) - fields)
    if unknown:
        raise ValueError(f"hf:{name} config keys {unknown} are no fields of its config (e.g. {sorted(fields)[:6]})")
    if spec.weights:
        model = _hf_from_directory(transformers, name, spec.weights, overrides)
    else:
        model = transformers.AutoModel.from_config(transformers.AutoConfig.for_model(name, **overrides))
    if hasattr(model, "vision_model") and hasattr(model, "text_model"):  # a vision-language pair: its image tower
        model = model.vision_model
    if spec.grad_checkpointing:
        model.gradient_checkpointing_enable()
    vision = getattr(model.config, "vision_config", model.config)
    size = int(vision.image_size)
    patches = (size // int(vision.patch_size)) ** 2
    model = _set_mode(model, spec)
    with torch.no_grad():  # in eval mode: the probe moves no statistics (TokenBackbone sets the training mode)
        tokens = model.eval()(pixel_values=torch.zeros(1, 3, size, size)).last_hidden_state.shape[1]
    return TokenBackbone(
        model,
        lambda m, x: m(pixel_values=x).last_hidden_state,
        dim,
        grid=spec.grid,
        mean=mean or ((0.5, 0.5, 0.5) if name.startswith("siglip") else IMAGENET_MEAN),
        std=std or ((0.5, 0.5, 0.5) if name.startswith("siglip") else IMAGENET_STD),
        image_size=(size, size),
        prefix_tokens=tokens - patches,
    )
