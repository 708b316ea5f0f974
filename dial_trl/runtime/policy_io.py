"""A :class:`~dial_trl.policy.model.FlowPolicy` built from a recipe's model config or checkpoint."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from dial_trl.policy.model import FlowPolicy
from dial_trl.policy.normalizer import Normalizer
from dial_trl.policy.pretrained import FlowPolicyConfig, SmolVLAPolicyConfig, save_pretrained
from dial_trl.policy.vla import VLA_POLICY, make_vla_policy
from dial_trl.runtime.checkpoint import CheckpointError, load_checkpoint


def make_policy(model_config: dict[str, Any], normalizer: Normalizer, *, load_weights: bool = True) -> FlowPolicy:
    """The policy of a recipe's model config: a :class:`FlowPolicy`, or with ``policy: smolvla`` a
    :class:`~dial_trl.policy.vla.SmolVLAFlowPolicy` (``load_weights=False``: without reading its SmolVLA weights
    directory, for a checkpoint whose state dict holds them)."""
    if model_config.get("policy", "flow") == VLA_POLICY:
        return make_vla_policy(model_config, normalizer, load_weights=load_weights)
    return FlowPolicyConfig.from_model_config(model_config).build(normalizer)


def policy_from_checkpoint(path: str | Path, kind: str | None = None) -> tuple[FlowPolicy, dict[str, Any]]:
    """Rebuild the policy (weights and normalisation statistics) from a recipe checkpoint → (policy, payload).
    ``kind``: the recipe checkpoint it must be ('sft' or 'grpo'); any other is refused naming the one to pass."""
    payload = load_checkpoint(path)
    if "model" not in payload or "model_config" not in payload:
        raise CheckpointError(f"{path} is not a dial_trl policy checkpoint")
    if kind is not None and payload.get("kind") != kind:
        recipe = {"sft": "recipes/sft.py", "grpo": "recipes/grpo_multi_intent.py"}.get(kind, kind)
        raise CheckpointError(
            f"{path} is a {payload.get('kind', 'unknown')!r} checkpoint, not {'an' if kind == 'sft' else 'a'} "
            f"{kind.upper()} one: pass the "
            f"runs/{kind}/<name>/checkpoints/last.pt of a {recipe} run"
        )
    import warnings

    from dial_trl.policy.encoders import RandomBackboneWarning

    config = _without_moved_weights(payload["model_config"])
    with warnings.catch_warnings():
        if config is not payload["model_config"]:  # the weights come from the state dict next, not at random
            warnings.simplefilter("ignore", RandomBackboneWarning)
        policy = make_policy(config, Normalizer.identity(), load_weights=False)
    load_policy_state(policy, payload["model"], path)
    return policy, payload


def _without_moved_weights(model_config: dict[str, Any]) -> dict[str, Any]:
    """A checkpoint's model config, its camera backbone's weights file dropped where that file is gone: the
    checkpoint's state dict holds the backbone's weights (torchvision and timm build their architecture from the
    name and the config overrides alone). An hf weights directory is still needed: its ``config.json`` is the
    architecture."""
    from pathlib import Path

    enc = dict(model_config.get("image_encoder") or {})
    weights, backend = str(enc.get("weights") or ""), str(enc.get("backend") or "")
    if not weights or not backend.startswith(("torchvision:", "timm:")) or Path(weights).expanduser().is_file():
        return model_config
    return {**model_config, "image_encoder": {**enc, "weights": ""}}


def load_policy_state(policy: FlowPolicy, state: dict[str, Any], source: str | Path) -> None:
    """``load_state_dict`` with a one-line error when the checkpoint's model has another architecture."""
    try:
        policy.load_state_dict(state)
    except RuntimeError as err:
        first = str(err).splitlines()[1].strip() if "\n" in str(err) else str(err)
        raise CheckpointError(
            f"{source} holds a model of another architecture than this config builds "
            f"(--model.dim/encoder_depth/head_depth/heads and --data.image_keys must match it): "
            f"{first}"
        ) from err


#: Where a run's exported policy goes, beside its resume checkpoints (LeRobot's ``pretrained_model/``).
PRETRAINED_DIR = "pretrained_model"


def export_pretrained(checkpoint: str | Path) -> Path:
    """Write the policy of a recipe checkpoint as ``<its directory>/pretrained_model/`` (``config.json`` and
    ``model.safetensors``, :mod:`dial_trl.policy.pretrained`), readable with
    ``dial_trl.policy.pretrained.from_pretrained``; returns the directory."""
    policy, payload = policy_from_checkpoint(checkpoint)
    unconditional = bool(payload.get("unconditional"))
    if payload["model_config"].get("policy", "flow") == VLA_POLICY:
        config: Any = SmolVLAPolicyConfig.from_model_config(payload["model_config"], unconditional=unconditional)
    else:
        config = FlowPolicyConfig.from_model_config(payload["model_config"], unconditional=unconditional)
    return save_pretrained(policy, Path(checkpoint).parent / PRETRAINED_DIR, config)
