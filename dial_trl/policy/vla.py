"""A LeRobot flow-matching VLA (SmolVLA) as DIAL's intent-conditioned flow policy (DIAL §3.1, §4.1).

DIAL fine-tunes a vision-language-action model whose flow-matching action expert decodes the 5 s trajectory (its
backbone is not public). :class:`SmolVLAFlowPolicy` puts LeRobot's SmolVLA (a SmolVLM backbone and a smaller
action expert that reads the VLM's keys and values, ten Euler steps; Shukor et al. 2025) behind the interface of
:class:`~dial_trl.policy.FlowPolicy` — ``encode``, ``velocity``, ``intent_logits`` — so the actor and its stored
path log-prob, the collector, the losses, the recipes and the evaluation run unchanged:

- **Prefix** (:meth:`SmolVLAFlowPolicy.encode`): every camera through the VLM's vision tower at its own resolution
  (resized with padding, scaled to [-1, 1] as SmolVLA expects), the routing command as the language prompt
  (:data:`ROUTE_PROMPTS`: WOD-E2E's routing intent is the instruction), and the normalised ego history and speed
  as SmolVLA's state token. One VLM pass fills its key/value cache; the prefix is that cache as one tensor
  ``[B, P, F]`` — per prefix token the VLM's last hidden state, every layer's keys and values, and the padding
  mask (:class:`PrefixLayout`) — so the actor can index, repeat and store it like any prefix.
- **Suffix** (:meth:`SmolVLAFlowPolicy.velocity`): SmolVLA's action–time embedding of (x_t, t) plus a learned
  **intent embedding** (8 intents + NULL) added to every action token, then the action expert over the cached
  prefix. DIAL §3.1: "an intent embedding is added to the noisy-action/time suffix before the model predicts the
  flow velocity". Why not the intent as the language prompt: the prefix would then depend on the intent, and each
  of a scene's C intents and the NULL branch of CFG would need its own VLM pass; here the VLM runs once per scene
  for its K samples and both CFG branches.
- **Action**: the 20 × 2 waypoint chunk (DIAL §3: 5 s at 4 Hz), normalised by the policy's
  :class:`~dial_trl.policy.normalizer.Normalizer` and zero-padded to SmolVLA's ``max_action_dim`` (32, so a
  pretrained expert's projections load); the velocity is the first two channels. SmolVLA's time convention is
  this project's (t = 1 noise, u = ε − a: :mod:`dial_trl.flow_time`).
- **Intent classifier**: an MLP on the VLM's mean hidden state over the unpadded prefix tokens.

Training modes (``mode``): ``expert`` (SmolVLA's default: the VLM frozen, the expert, the state and action
projections and the intent embedding trained), ``lora`` (that plus low-rank adapters, peft, on the VLM's language
layers) and ``full``. ``grad_checkpointing`` recomputes each VLM pass and each expert call in backward.

Offline only: the VLM's architecture and tokenizer come from a local ``save_pretrained`` directory (``vlm``), the
weights from a local SmolVLA policy directory (``weights``: its ``config.json`` and ``model.safetensors``); nothing
is downloaded. :func:`write_tiny_smolvlm` writes a tiny random one (~0.2 M parameters) for tests and CPU smoke runs.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from torch import nn

from dial_trl import keys
from dial_trl.files import publish_directory
from dial_trl.intents import NUM_INTENTS, Route
from dial_trl.policy.encoders import inject_lora, unit_float_image
from dial_trl.policy.normalizer import Normalizer
from dial_trl.precision import autocast, check_precision

#: The ``--model.policy`` value of this adapter (the default, ``flow``, is :class:`~dial_trl.policy.FlowPolicy`).
VLA_POLICY = "smolvla"
#: The policies a recipe builds (``--model.policy``).
POLICY_KINDS = ("flow", VLA_POLICY)
#: What trains (module doc): SmolVLA's own default first.
VLA_MODES = ("expert", "lora", "full")
#: The VLM linear layers LoRA adapts under ``mode="lora"`` (the attention projections of SmolVLM's language layers).
VLA_LORA_TARGETS = "q_proj,k_proj,v_proj,o_proj"
#: The language prompt of each WOD-E2E routing command (``observation.route``).
ROUTE_PROMPTS: Mapping[int, str] = {
    int(Route.UNKNOWN): "drive on",
    int(Route.GO_STRAIGHT): "go straight",
    int(Route.GO_LEFT): "turn left",
    int(Route.GO_RIGHT): "turn right",
}
#: SmolVLA's state token input: the flattened ego history and the initial speed.
STATE_INPUT = keys.PAST_STEPS * keys.STATE_DIM + 1
#: The architecture fields of a SmolVLA policy's ``config.json`` that must match the adapter's (SmolVLA's defaults).
ARCHITECTURE_DEFAULTS: Mapping[str, Any] = {
    "num_vlm_layers": 16,
    "num_expert_layers": -1,
    "self_attn_every_n_layers": 2,
    "expert_width_multiplier": 0.75,
    "attention_mode": "cross_attn",
    "max_action_dim": 32,
}
WEIGHTS_FILE = "model.safetensors"


def _require_transformers() -> None:
    import importlib.util

    missing = [m for m in ("transformers", "num2words") if importlib.util.find_spec(m) is None]
    if missing:
        raise ImportError(f"the SmolVLA policy needs {', '.join(missing)}: pip install 'dial-trl[vla]'")


def _local_dir(path: str | Path, what: str, needs: Sequence[str]) -> Path:
    """``path`` as an existing local directory holding ``needs``, else one line naming it (never a hub id)."""
    directory = Path(path).expanduser()
    if not str(path) or not directory.is_dir():
        raise ValueError(
            f"{what} {str(path)!r} is no local directory (nothing is downloaded: pass a save_pretrained directory)"
        )
    missing = [n for n in needs if not (directory / n).is_file()]
    if missing:
        raise ValueError(f"{what} {directory} lacks {', '.join(missing)}")
    return directory.resolve()


#: The tiny SmolVLM of :func:`write_tiny_smolvlm`: a 32 × 32 vision tower of one layer (8 × 8 patches), a two-layer
#: language model of width 64, pixel shuffle 2 (four tokens per image).
TINY_VISION: Mapping[str, Any] = {
    "hidden_size": 32,
    "intermediate_size": 64,
    "num_hidden_layers": 1,
    "num_attention_heads": 2,
    "image_size": 32,
    "patch_size": 8,
}
TINY_TEXT: Mapping[str, Any] = {
    "hidden_size": 64,
    "intermediate_size": 128,
    "num_hidden_layers": 2,
    "num_attention_heads": 4,
    "num_key_value_heads": 2,
    "head_dim": 16,
    "max_position_embeddings": 256,
}


def write_smolvlm_config(
    directory: str | Path, *, vision: Mapping[str, Any], text: Mapping[str, Any], scale_factor: int
) -> Path:
    """Write a SmolVLM configuration of the given vision and language architecture (transformers' ``SmolVLMConfig``
    fields), with a word-level tokenizer of the route prompts and a processor, to ``directory`` — no weights: the
    adapter builds the model at random from the config. Offline and deterministic; for tests, CPU smoke runs and
    cost benchmarks at a real model's size (``tools/bench_vla.py``), never for a trained policy."""
    _require_transformers()
    from tokenizers import Tokenizer, models, pre_tokenizers
    from transformers import (
        PreTrainedTokenizerFast,
        SmolVLMConfig,
        SmolVLMImageProcessor,
        SmolVLMProcessor,
        SmolVLMVideoProcessor,
    )

    special = ["<pad>", "<unk>", "<end_of_utterance>", "<fake_token_around_image>", "<global-img>", "<image>"]
    words = sorted({w for prompt in ROUTE_PROMPTS.values() for w in prompt.split()})
    vocab = {w: i for i, w in enumerate([*special, "<video>", *words])}
    tokenizer = Tokenizer(models.WordLevel(vocab, unk_token="<unk>"))
    tokenizer.pre_tokenizer = pre_tokenizers.WhitespaceSplit()
    fast = PreTrainedTokenizerFast(
        tokenizer_object=tokenizer,
        pad_token="<pad>",
        unk_token="<unk>",
        extra_special_tokens={
            "fake_image_token": "<fake_token_around_image>",
            "global_image_token": "<global-img>",
            "image_token": "<image>",
            "end_of_utterance_token": "<end_of_utterance>",
        },
    )
    text = {"model_type": "llama", "vocab_size": len(vocab), "pad_token_id": 0, **text}
    config = SmolVLMConfig(
        vision_config=dict(vision), text_config=text, scale_factor=scale_factor, image_token_id=vocab["<image>"]
    )
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    config.save_pretrained(directory)
    side = int(vision["image_size"])
    image_processor = SmolVLMImageProcessor(
        size={"longest_edge": side}, max_image_size={"longest_edge": side}, do_image_splitting=False
    )
    tokens = (side // int(vision["patch_size"])) ** 2 // scale_factor**2
    processor = SmolVLMProcessor(
        image_processor=image_processor, tokenizer=fast, video_processor=SmolVLMVideoProcessor(), image_seq_len=tokens
    )
    processor.save_pretrained(directory)
    return directory


def write_tiny_smolvlm(directory: str | Path) -> Path:
    """:func:`write_smolvlm_config` of the tiny SmolVLM (:data:`TINY_VISION`, :data:`TINY_TEXT`; ~0.2 M parameters
    with its action expert): tests and CPU smoke runs only."""
    return write_smolvlm_config(directory, vision=TINY_VISION, text=TINY_TEXT, scale_factor=2)


@dataclasses.dataclass(frozen=True)
class PrefixLayout:
    """Where each part lies along the feature axis of the packed prefix ``[B, P, F]``: the VLM's last hidden state
    (``hidden`` channels), then per layer its keys and values (``kv`` = heads × head dim channels each), then the
    padding mask (one channel, 1.0 for a real token)."""

    hidden: int
    layers: int
    kv_heads: int
    head_dim: int

    @property
    def kv(self) -> int:
        return self.kv_heads * self.head_dim

    @property
    def features(self) -> int:
        return self.hidden + 2 * self.layers * self.kv + 1

    def pack(self, hidden: torch.Tensor, cache: Any, pad: torch.Tensor) -> torch.Tensor:
        b, p = pad.shape
        parts = [hidden.float()]
        for layer in cache.layers:  # [B, heads, P, head dim] each
            parts += [z.transpose(1, 2).reshape(b, p, self.kv).float() for z in (layer.keys, layer.values)]
        return torch.cat([*parts, pad.float().unsqueeze(-1)], dim=-1)

    def hidden_of(self, prefix: torch.Tensor) -> torch.Tensor:
        return prefix[..., : self.hidden]

    def mask_of(self, prefix: torch.Tensor) -> torch.Tensor:
        return prefix[..., -1] > 0.5

    def cache_of(self, prefix: torch.Tensor) -> Any:
        """A fresh key/value cache of the packed prefix (the expert's self-attention layers append to it)."""
        from transformers import DynamicCache

        cache = DynamicCache()
        m, p = prefix.shape[:2]
        for i in range(self.layers):
            start = self.hidden + 2 * i * self.kv
            k, v = (
                prefix[..., s : s + self.kv].reshape(m, p, self.kv_heads, self.head_dim)
                for s in (start, start + self.kv)
            )
            cache.update(k.transpose(1, 2), v.transpose(1, 2), i)
        return cache


class VLAIntentClassifier(nn.Module):
    """Packed prefix → intent logits [B, 8]: an MLP on the VLM's hidden state averaged over the real prefix tokens
    (DIAL §3.1: "a lightweight prefix classifier predicts the intent from the visual-state context")."""

    def __init__(self, layout: PrefixLayout, width: int = 128):
        super().__init__()
        self.layout = layout
        h = layout.hidden
        self.net = nn.Sequential(nn.LayerNorm(h), nn.Linear(h, width), nn.SiLU(), nn.Linear(width, NUM_INTENTS))

    def forward(self, prefix: torch.Tensor) -> torch.Tensor:
        mask = self.layout.mask_of(prefix).unsqueeze(-1).float()
        pooled = (self.layout.hidden_of(prefix) * mask).sum(1) / mask.sum(1).clamp(min=1.0)
        return self.net(pooled)


class SmolVLAFlowPolicy(nn.Module):
    """LeRobot's SmolVLA as a DIAL flow policy (module doc): the interface of :class:`~dial_trl.policy.FlowPolicy`.

    Args:
        normalizer: state, speed and action statistics (saved in the state dict).
        vlm: a local SmolVLM ``save_pretrained`` directory: its ``config.json`` (the architecture) and its
            tokenizer and processor files. Its weights are not read: they come from ``weights`` (or stay random).
        weights: a local SmolVLA policy directory (``config.json``, ``model.safetensors``, as LeRobot's
            ``save_pretrained`` writes it, e.g. ``lerobot/smolvla_base``); empty: random initialisation. Its
            architecture fields must equal this adapter's (:data:`ARCHITECTURE_DEFAULTS`); a state projection of
            another width (SmolVLA's is 32 wide, the ego history here :data:`STATE_INPUT`) starts fresh.
        image_keys: the cameras the VLM reads.
        mode: :data:`VLA_MODES`.
        lora_rank, lora_targets: the adapters of ``mode="lora"``.
        grad_checkpointing: recompute each VLM pass and each expert call in backward.
        num_vlm_layers … max_action_dim: SmolVLA's architecture (its defaults, :data:`ARCHITECTURE_DEFAULTS`).
    """

    def __init__(
        self,
        normalizer: Normalizer,
        *,
        vlm: str | Path,
        weights: str | Path = "",
        image_keys: Sequence[str] = (keys.BEV,),
        mode: str = "expert",
        lora_rank: int = 8,
        lora_targets: str = VLA_LORA_TARGETS,
        grad_checkpointing: bool = False,
        num_vlm_layers: int = ARCHITECTURE_DEFAULTS["num_vlm_layers"],
        num_expert_layers: int = ARCHITECTURE_DEFAULTS["num_expert_layers"],
        self_attn_every_n_layers: int = ARCHITECTURE_DEFAULTS["self_attn_every_n_layers"],
        expert_width_multiplier: float = ARCHITECTURE_DEFAULTS["expert_width_multiplier"],
        attention_mode: str = ARCHITECTURE_DEFAULTS["attention_mode"],
        max_action_dim: int = ARCHITECTURE_DEFAULTS["max_action_dim"],
    ):
        super().__init__()
        if mode not in VLA_MODES:
            raise ValueError(f"mode must be one of {VLA_MODES}, got {mode!r}")
        if max_action_dim < keys.WAYPOINT_DIM:
            raise ValueError(f"max_action_dim must be at least {keys.WAYPOINT_DIM}, got {max_action_dim}")
        _require_transformers()
        vlm_dir = _local_dir(vlm, "the VLM directory", ("config.json",))
        weights_dir = (
            _local_dir(weights, "the SmolVLA weights directory", ("config.json", WEIGHTS_FILE)) if weights else None
        )
        from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig
        from lerobot.policies.smolvla.modeling_smolvla import VLAFlowMatching

        arch = {
            "num_vlm_layers": num_vlm_layers,
            "num_expert_layers": num_expert_layers,
            "self_attn_every_n_layers": self_attn_every_n_layers,
            "expert_width_multiplier": expert_width_multiplier,
            "attention_mode": attention_mode,
            "max_action_dim": max_action_dim,
        }
        if weights_dir is not None:
            _check_architecture(weights_dir, arch)
        config = SmolVLAConfig(
            vlm_model_name=str(vlm_dir),
            load_vlm_weights=False,  # the VLM from its config; a SmolVLA checkpoint holds its weights
            chunk_size=keys.FUTURE_STEPS,
            n_action_steps=keys.FUTURE_STEPS,
            max_state_dim=STATE_INPUT,
            train_expert_only=mode != "full",
            freeze_vision_encoder=mode != "full",
            device="cpu",
            **arch,
        )
        with contextlib.redirect_stdout(io.StringIO()):  # LeRobot prints its layer truncation
            self.model = VLAFlowMatching(config)
        self.normalizer = normalizer
        self.image_keys = tuple(image_keys)
        self.mode, self.grad_checkpointing = mode, grad_checkpointing
        self.precision = "fp32"
        vwe = self.model.vlm_with_expert
        text = vwe.config.text_config
        self.image_size = int(vwe.config.vision_config.image_size)
        self.layout = PrefixLayout(
            int(text.hidden_size), vwe.num_vlm_layers, int(text.num_key_value_heads), int(text.head_dim)
        )
        self.intent = nn.Embedding(NUM_INTENTS + 1, vwe.expert_hidden_size)  # 0 … 7 and NULL = 8
        nn.init.normal_(self.intent.weight, std=0.02)  # small: a pretrained expert starts close to its own suffix
        self.classifier = VLAIntentClassifier(self.layout)
        tokens = vwe.processor.tokenizer(
            [ROUTE_PROMPTS[r] for r in sorted(ROUTE_PROMPTS)], padding="longest", return_tensors="pt"
        )
        self.register_buffer("prompt_tokens", tokens["input_ids"], persistent=False)
        self.register_buffer("prompt_masks", tokens["attention_mask"].bool(), persistent=False)
        if weights_dir is not None:
            self.loaded_weights = load_smolvla_weights(self.model, weights_dir)
        if mode == "lora":
            _add_lora(vwe.vlm.model.text_model, lora_rank, lora_targets)

    @property
    def observation_keys(self) -> tuple[str, ...]:
        return (*keys.OBSERVATION_KEYS, *self.image_keys)

    @property
    def kernels(self) -> str:
        return "exact"

    def set_kernels(self, kernels: str) -> SmolVLAFlowPolicy:
        """Accepted for :class:`~dial_trl.policy.FlowPolicy`'s interface: LeRobot's layers have no kernel choice."""
        from dial_trl.policy.model import check_kernels

        check_kernels(kernels)
        return self

    def set_precision(self, precision: str) -> SmolVLAFlowPolicy:
        """``"fp32"`` or ``"bf16"`` (autocast; the packed prefix and the velocity stay float32, so path
        log-probs are computed in float32)."""
        self.precision = check_precision(precision)
        return self

    def _images(self, obs: Mapping[str, torch.Tensor]) -> list[torch.Tensor]:
        from lerobot.policies.common.vla_utils import resize_with_pad

        size = self.image_size
        return [resize_with_pad(unit_float_image(obs[k]), size, size, pad_value=0) * 2.0 - 1.0 for k in self.image_keys]

    def _embed_prefix(
        self, images: Sequence[torch.Tensor], tokens: torch.Tensor, token_masks: torch.Tensor, state: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """SmolVLA's prefix embedding (LeRobot's ``VLAFlowMatching.embed_prefix`` without image special tokens, its
        default): each camera's vision-tower tokens through the connector, the prompt's token embeddings, both
        scaled by sqrt(width), then the state token, which the image and language tokens do not attend to →
        (embeddings [B, P, W], padding mask [B, P], attention-block marks [B, P]). Written here because LeRobot's
        reads the vision tower's dtype from its parameters, which a functional call (the GRPO loss's frozen
        reference) does not have."""
        vlm = self.model.vlm_with_expert.get_vlm_model()
        b, device = state.shape[0], state.device
        embs, pads, blocks = [], [], []
        for image in images:
            emb = vlm.connector(vlm.vision_model(pixel_values=image).last_hidden_state)
            embs.append(emb * torch.tensor(emb.shape[-1] ** 0.5, dtype=emb.dtype, device=emb.device))
            pads.append(torch.ones(b, emb.shape[1], dtype=torch.bool, device=device))
            blocks.append(torch.zeros(emb.shape[1], dtype=torch.bool, device=device))
        lang = vlm.text_model.get_input_embeddings()(tokens)
        embs.append(lang * math.sqrt(lang.shape[-1]))
        pads.append(token_masks)
        blocks.append(torch.zeros(lang.shape[1], dtype=torch.bool, device=device))
        embs.append(self.model.state_proj(state)[:, None, :])
        pads.append(torch.ones(b, 1, dtype=torch.bool, device=device))
        blocks.append(torch.ones(1, dtype=torch.bool, device=device))
        return torch.cat(embs, dim=1), torch.cat(pads, dim=1), torch.cat(blocks)[None, :].expand(b, -1)

    def _prefix(self, state: torch.Tensor, route: torch.Tensor, *images: torch.Tensor) -> torch.Tensor:
        from lerobot.policies.common.vla_utils import make_att_2d_masks

        embs, pad, att = self._embed_prefix(images, self.prompt_tokens[route], self.prompt_masks[route], state)
        (hidden, _), cache = self.model.vlm_with_expert.forward(
            attention_mask=make_att_2d_masks(pad, att),
            position_ids=torch.cumsum(pad, dim=1) - 1,
            past_key_values=None,
            inputs_embeds=[embs, None],
            use_cache=True,
        )
        return self.layout.pack(hidden, cache, pad)

    def encode(self, obs: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """The packed prefix [B, P, F] (:class:`PrefixLayout`) of a flat batch of observations."""
        state = self.normalizer.normalize_state(obs[keys.STATE].float())
        speed = self.normalizer.normalize_speed(obs[keys.INIT_SPEED].float().reshape(state.shape[0], 1))
        route = obs[keys.ROUTE].reshape(-1).long().clamp(0, len(ROUTE_PROMPTS) - 1).to(self.prompt_tokens.device)
        args = (torch.cat([state.flatten(1), speed], dim=-1), route, *self._images(obs))
        with autocast(state.device, self.precision):
            return self._checkpointed(self._prefix, *args)

    def _velocity(self, prefix: torch.Tensor, x: torch.Tensor, t: torch.Tensor, intent: torch.Tensor) -> torch.Tensor:
        from lerobot.policies.common.vla_utils import make_att_2d_masks

        model = self.model
        m = x.shape[0]
        padded = nn.functional.pad(x, (0, model.config.max_action_dim - x.shape[-1]))
        embs, suffix_pad, suffix_att = model.embed_suffix(padded, t.reshape(m).to(x.dtype))
        embs = embs + self.intent(intent.reshape(-1).long()).unsqueeze(1).to(embs.dtype)
        prefix_pad = self.layout.mask_of(prefix)
        masks = torch.cat(
            [prefix_pad[:, None, :].expand(m, embs.shape[1], -1), make_att_2d_masks(suffix_pad, suffix_att)], dim=2
        )
        positions = prefix_pad.sum(-1, keepdim=True) + torch.cumsum(suffix_pad, dim=1) - 1
        (_, out), _ = model.vlm_with_expert.forward(
            attention_mask=masks,
            position_ids=positions,
            past_key_values=self.layout.cache_of(prefix),
            inputs_embeds=[None, embs],
            use_cache=True,
        )
        return model.action_out_proj(out[:, -keys.FUTURE_STEPS :].float())[..., : keys.WAYPOINT_DIM].float()

    def velocity(self, prefix: torch.Tensor, x: torch.Tensor, t: torch.Tensor, intent: torch.Tensor) -> torch.Tensor:
        """Flow velocity [M, 20, 2] in normalised action space; all inputs share the flat batch dimension."""
        with autocast(x.device, self.precision):
            return self._checkpointed(self._velocity, prefix, x, t, intent)

    def intent_logits(self, prefix: torch.Tensor) -> torch.Tensor:
        return self.classifier(prefix.float())

    def _checkpointed(self, fn: Any, *args: torch.Tensor) -> torch.Tensor:
        if self.grad_checkpointing and self.training and torch.is_grad_enabled():
            from torch.utils.checkpoint import checkpoint

            return checkpoint(fn, *args, use_reentrant=False)
        return fn(*args)


def _check_architecture(weights_dir: Path, arch: Mapping[str, Any]) -> None:
    try:
        saved = json.loads((weights_dir / "config.json").read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{weights_dir / 'config.json'}: not a SmolVLA config ({err})") from None
    if saved.get("type", "smolvla") != "smolvla":
        raise ValueError(f"{weights_dir} holds a {saved.get('type')!r} policy, not a SmolVLA one")
    wrong = [f"{k} {saved[k]!r} (here {v!r})" for k, v in arch.items() if k in saved and saved[k] != v]
    if wrong:
        raise ValueError(
            f"{weights_dir} was saved with another architecture: {', '.join(wrong)}; set --model.vla.* to match"
        )


def load_smolvla_weights(model: nn.Module, weights_dir: Path) -> dict[str, list[str]]:
    """Load a SmolVLA policy's ``model.safetensors`` (keys ``model.<VLAFlowMatching parameter>``) into ``model``
    → ``{"loaded": [...], "fresh": [...]}``. Tensors of another shape (the state projection) keep their random
    initialisation and are named; a file that fits none of the model, or lacks some of its VLM or expert, is a
    one-line :class:`ValueError`."""
    from safetensors.torch import load_file

    try:
        saved = load_file(str(weights_dir / WEIGHTS_FILE))
    except Exception as err:  # safetensors raises its own error kinds for a damaged file
        raise ValueError(
            f"{weights_dir / WEIGHTS_FILE}: not a safetensors file ({str(err).splitlines()[0][:200]})"
        ) from None
    own = model.state_dict()
    saved = {k.removeprefix("model."): v for k, v in saved.items()}
    fits = {k: v for k, v in saved.items() if k in own and own[k].shape == v.shape}
    fresh = sorted(k for k in own if k not in fits)
    lacking = [k for k in fresh if not k.startswith("state_proj.")]
    if lacking:
        raise ValueError(
            f"{weights_dir / WEIGHTS_FILE} is not the weights of this SmolVLA: {len(lacking)} of its "
            f"{len(own)} tensors missing or of another shape (first: {lacking[0]})"
        )
    model.load_state_dict(fits, strict=False)
    return {"loaded": sorted(fits), "fresh": fresh}


def _add_lora(module: nn.Module, rank: int, targets: str) -> None:
    try:
        import peft
    except ImportError:
        raise ImportError("--model.vla.mode lora needs peft: pip install 'dial-trl[vla]'") from None
    inject_lora(peft, module, rank, targets, "the SmolVLM language model")


def ensure_tiny_smolvlm(directory: str | Path) -> Path:
    """:func:`write_tiny_smolvlm` at ``directory`` unless it holds a VLM config already; written beside it and
    renamed into place (:func:`dial_trl.files.publish_directory`), so a concurrent reader never sees half of it."""
    return publish_directory(directory, write_tiny_smolvlm, done="config.json")


def make_vla_policy(model_config: Mapping[str, Any], normalizer: Normalizer, *, load_weights: bool = True) -> Any:
    """A :class:`SmolVLAFlowPolicy` from a recipe's model config (``image_keys`` and the ``vla`` group of
    ``recipes/configuration_sft.py``); ``load_weights=False`` skips the SmolVLA weights directory (a checkpoint's
    state dict holds every weight)."""
    vla = dict(model_config["vla"])
    if vla.pop("build_tiny", False):
        ensure_tiny_smolvlm(vla["vlm"])
    if not load_weights:
        vla["weights"] = ""
    return SmolVLAFlowPolicy(normalizer, image_keys=tuple(model_config["image_keys"]), **vla)
