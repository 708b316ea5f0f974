"""A trained flow policy as LeRobot saves its policies: a ``pretrained_model/`` directory with ``config.json`` and
``model.safetensors``.

LeRobot writes a policy as its config (a ``PreTrainedConfig``: the policy ``type``, its ``input_features`` and
``output_features`` with their types and shapes, its hyperparameters) beside its weights in safetensors, and loads
it back with ``from_pretrained``. :class:`FlowPolicyConfig` is that config for :class:`~dial_trl.policy.FlowPolicy`
(DIAL §3.1: a scene encoder, a flow-matching head over the 20 × 2 waypoint chunk at 4 Hz, conditioned on one of
eight intents or NULL, and the intent classifier), :class:`SmolVLAPolicyConfig` the same for the SmolVLA-based
policy (:mod:`dial_trl.policy.vla`), and :func:`save_pretrained` / :func:`from_pretrained` write and read the
directory of either. Safetensors holds tensors only, so loading runs no code; the config is plain JSON.

The recipes export ``<run>/pretrained_model/`` when a training finishes (GRPO: also
``<run>/pretrained_model_best/``, the checkpoint selected on the held-out split). The run's ``checkpoints/*.pt``
stay what a resume reads: they also hold the optimizer, the schedulers and every random generator.

Not a subclass of LeRobot's ``PreTrainedConfig``: that class registers policy types in LeRobot's factory and its
fields (``normalization_mapping``, ``n_obs_steps``, the optimizer preset) belong to LeRobot's training loop, which
does not run this policy; the field names that mean the same here are LeRobot's.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from dial_trl import keys
from dial_trl.files import atomic_write_text, durable_replace
from dial_trl.intents import NUM_INTENTS
from dial_trl.policy.encoders import ImageEncoderSpec
from dial_trl.policy.guidance import DEPLOYMENT_WEIGHT

CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
#: LeRobot's ``type`` of this policy.
POLICY_TYPE = "dial_flow"
#: LeRobot's ``type`` of a SmolVLA-based policy (:class:`SmolVLAPolicyConfig`).
VLA_CONFIG_TYPE = "dial_smolvla"


def _check_type(config: Any, policy_type: str) -> None:
    if config.type != policy_type:
        raise ValueError(f"a {policy_type!r} policy config, not {config.type!r}")


def _fill_features(config: Any) -> None:
    """LeRobot's ``input_features`` (state, speed, route, each camera, the intent unless ``unconditional``) and
    ``output_features`` (the 20 × 2 waypoint action) of ``config``, where it has none."""
    config.image_keys = list(config.image_keys)
    if not config.input_features:
        shapes = {k: list(keys.FRAME_SHAPES[k]) for k in keys.OBSERVATION_KEYS}
        config.input_features = {k: {"type": "STATE", "shape": s} for k, s in shapes.items()}
        config.input_features.update({k: {"type": "VISUAL", "shape": [3]} for k in config.image_keys})
        if not config.unconditional:
            config.input_features[keys.INTENT] = {"type": "STATE", "shape": [1]}
    if not config.output_features:
        config.output_features = {keys.ACTION: {"type": "ACTION", "shape": list(keys.FRAME_SHAPES[keys.ACTION])}}


def _from_dict(cls: type, data: Mapping[str, Any]) -> Any:
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ValueError(f"unknown policy config fields {unknown} (a config of another policy or version?)")
    return cls(**dict(data))


@dataclasses.dataclass
class FlowPolicyConfig:
    """What rebuilds a :class:`~dial_trl.policy.FlowPolicy` (module doc); LeRobot's names where they mean the same.

    ``input_features`` / ``output_features`` map each key to ``{"type": ..., "shape": [...]}`` (LeRobot's
    ``PolicyFeature``: ``STATE``, ``VISUAL``, ``ACTION``; a camera's height and width are the data's, not fixed).
    ``chunk_size`` = ``n_action_steps`` = 20 waypoints (DIAL §3: 5 s at 4 Hz). ``unconditional``: an ordinary SFT
    model (no intents). ``cfg_weight``: the deployment CFG weight w
    (:data:`~dial_trl.policy.guidance.DEPLOYMENT_WEIGHT`).
    """

    dim: int
    encoder_depth: int
    head_depth: int
    heads: int
    image_keys: list[str]
    conditioning: str = "additive"
    image_encoder: dict[str, Any] = dataclasses.field(default_factory=lambda: ImageEncoderSpec().to_dict())
    unconditional: bool = False
    num_intents: int = NUM_INTENTS
    cfg_weight: float = DEPLOYMENT_WEIGHT
    chunk_size: int = keys.FUTURE_STEPS
    n_action_steps: int = keys.FUTURE_STEPS
    type: str = POLICY_TYPE
    input_features: dict[str, dict[str, Any]] = dataclasses.field(default_factory=dict)
    output_features: dict[str, dict[str, Any]] = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        _check_type(self, POLICY_TYPE)
        _fill_features(self)

    @classmethod
    def from_model_config(cls, model_config: Mapping[str, Any], *, unconditional: bool = False) -> FlowPolicyConfig:
        """From a recipe checkpoint's ``model_config`` (``dim``, depths, ``heads``, ``image_keys``,
        ``conditioning``, ``image_encoder``)."""
        return cls(
            dim=int(model_config["dim"]),
            encoder_depth=int(model_config["encoder_depth"]),
            head_depth=int(model_config["head_depth"]),
            heads=int(model_config["heads"]),
            image_keys=list(model_config["image_keys"]),
            conditioning=model_config.get("conditioning", "additive"),  # checkpoints from before the option
            image_encoder=ImageEncoderSpec.from_dict(model_config.get("image_encoder")).to_dict(),
            unconditional=unconditional,
        )

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> FlowPolicyConfig:
        return _from_dict(cls, data)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def build(self, normalizer: Any = None) -> Any:
        """The :class:`~dial_trl.policy.FlowPolicy` this config describes (identity normalisation unless given:
        :func:`from_pretrained` loads the statistics with the weights)."""
        from dial_trl.policy.model import FlowPolicy
        from dial_trl.policy.normalizer import Normalizer

        return FlowPolicy(
            normalizer if normalizer is not None else Normalizer.identity(),
            image_keys=tuple(self.image_keys),
            dim=self.dim,
            encoder_depth=self.encoder_depth,
            head_depth=self.head_depth,
            heads=self.heads,
            conditioning=self.conditioning,
            image_encoder=ImageEncoderSpec.from_dict(self.image_encoder),
        )


@dataclasses.dataclass
class SmolVLAPolicyConfig:
    """What rebuilds a :class:`~dial_trl.policy.vla.SmolVLAFlowPolicy` from a ``pretrained_model/`` directory (the
    counterpart of :class:`FlowPolicyConfig`, LeRobot's field names where they mean the same). ``vla``: the adapter's
    arguments (the VLM directory is still needed: its config is the architecture, its tokenizer the prompts); the
    weights are the directory's ``model.safetensors``."""

    image_keys: list[str]
    vla: dict[str, Any]
    unconditional: bool = False
    num_intents: int = NUM_INTENTS
    cfg_weight: float = DEPLOYMENT_WEIGHT
    chunk_size: int = keys.FUTURE_STEPS
    n_action_steps: int = keys.FUTURE_STEPS
    type: str = VLA_CONFIG_TYPE
    input_features: dict[str, dict[str, Any]] = dataclasses.field(default_factory=dict)
    output_features: dict[str, dict[str, Any]] = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        _check_type(self, VLA_CONFIG_TYPE)
        self.vla = {k: v for k, v in self.vla.items() if k not in ("weights", "build_tiny")}
        _fill_features(self)

    @classmethod
    def from_model_config(
        cls, model_config: Mapping[str, Any], *, unconditional: bool = False, cfg_weight: float = DEPLOYMENT_WEIGHT
    ) -> SmolVLAPolicyConfig:
        """From a recipe checkpoint's ``model_config`` (``image_keys`` and its ``vla`` group)."""
        return cls(
            image_keys=list(model_config["image_keys"]),
            vla=dict(model_config["vla"]),
            unconditional=unconditional,
            cfg_weight=cfg_weight,
        )

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> SmolVLAPolicyConfig:
        return _from_dict(cls, data)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def build(self, normalizer: Any = None) -> Any:
        """The :class:`~dial_trl.policy.vla.SmolVLAFlowPolicy` this config describes (identity normalisation unless
        given: :func:`from_pretrained` loads the statistics with the weights)."""
        from dial_trl.policy.normalizer import Normalizer
        from dial_trl.policy.vla import SmolVLAFlowPolicy

        norm = normalizer if normalizer is not None else Normalizer.identity()
        return SmolVLAFlowPolicy(norm, image_keys=tuple(self.image_keys), **self.vla)


def save_pretrained(policy: torch.nn.Module, directory: str | Path, config: FlowPolicyConfig) -> Path:
    """Write ``directory/config.json`` and ``directory/model.safetensors`` (every weight and normalisation
    statistic of ``policy``), each atomically; returns ``directory``."""
    from safetensors.torch import save_model

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    tmp = directory / f".{WEIGHTS_FILE}.tmp-{os.getpid()}"
    try:
        save_model(policy, str(tmp))
        os.chmod(tmp, 0o644)  # safetensors writes its file private; a checkpoint is as readable as the run's others
        durable_replace(tmp, directory / WEIGHTS_FILE)
    finally:
        if tmp.exists():
            tmp.unlink()
    atomic_write_text(directory / CONFIG_FILE, json.dumps(config.to_dict(), indent=1) + "\n")
    return directory


def from_pretrained(directory: str | Path) -> tuple[Any, Any]:
    """Rebuild a policy written by :func:`save_pretrained` → (policy in eval mode, config). A directory without
    both files, a config of another policy, or weights of another architecture is a one-line :class:`ValueError`."""
    from safetensors import SafetensorError
    from safetensors.torch import load_model

    directory = Path(directory)
    missing = [n for n in (CONFIG_FILE, WEIGHTS_FILE) if not (directory / n).is_file()]
    if missing:
        raise ValueError(f"{directory} is no pretrained policy directory: {missing} missing")
    try:
        data = json.loads((directory / CONFIG_FILE).read_text())
        if isinstance(data, dict) and data.get("type") == VLA_CONFIG_TYPE:  # a SmolVLA-based policy
            config: Any = SmolVLAPolicyConfig.from_dict(data)
        else:
            config = FlowPolicyConfig.from_dict(data)
    except (json.JSONDecodeError, TypeError, KeyError) as err:
        raise ValueError(f"{directory / CONFIG_FILE}: not a policy config ({err})") from None
    policy = config.build()
    try:
        load_model(policy, str(directory / WEIGHTS_FILE), strict=True)
    except (RuntimeError, SafetensorError, OSError) as err:
        first = str(err).strip().splitlines()[0][:300]
        raise ValueError(f"{directory / WEIGHTS_FILE}: not the weights of this config's policy ({first})") from None
    return policy.eval(), config
