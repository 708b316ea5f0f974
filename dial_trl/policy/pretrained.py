"""A trained flow policy as LeRobot saves its policies: a ``pretrained_model/`` directory with ``config.json`` and
``model.safetensors``.

LeRobot writes a policy as its config (a ``PreTrainedConfig``: the policy ``type``, its ``input_features`` and
``output_features`` with their types and shapes, its hyperparameters) beside its weights in safetensors, and loads
it back with ``from_pretrained``. :class:`FlowPolicyConfig` is that config for :class:`~dial_trl.policy.FlowPolicy`
(DIAL §3.1: a scene encoder, a flow-matching head over the 20 × 2 waypoint chunk at 4 Hz, conditioned on one of
eight intents or NULL, and the intent classifier), and :func:`save_pretrained` / :func:`from_pretrained` write and
read the directory. Safetensors holds tensors only, so loading runs no code; the config is plain JSON.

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
        if self.type != POLICY_TYPE:
            raise ValueError(f"a {POLICY_TYPE!r} policy config, not {self.type!r}")
        self.image_keys = list(self.image_keys)
        if not self.input_features:
            shapes = {k: list(keys.FRAME_SHAPES[k]) for k in keys.OBSERVATION_KEYS}
            self.input_features = {k: {"type": "STATE", "shape": s} for k, s in shapes.items()}
            self.input_features.update({k: {"type": "VISUAL", "shape": [3]} for k in self.image_keys})
            if not self.unconditional:
                self.input_features[keys.INTENT] = {"type": "STATE", "shape": [1]}
        if not self.output_features:
            self.output_features = {keys.ACTION: {"type": "ACTION", "shape": list(keys.FRAME_SHAPES[keys.ACTION])}}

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
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ValueError(f"unknown policy config fields {unknown} (a config of another policy or version?)")
        return cls(**dict(data))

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
        from dial_trl.policy.vla import VLA_CONFIG_TYPE, SmolVLAPolicyConfig

        if isinstance(data, dict) and data.get("type") == VLA_CONFIG_TYPE:  # a SmolVLA-based policy
            config = SmolVLAPolicyConfig.from_dict(data)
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
