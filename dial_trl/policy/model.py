"""The intent-conditioned flow-matching trajectory policy: pi0-style prefix/suffix (DIAL §3.1).

- **Prefix** (:class:`SceneEncoder`): tokens from the scene — a small CNN over each image feature (the BEV by
  default, cameras too on WOD-E2E), one token for the ego past states and speed, one for the routing command —
  refined by a transformer encoder. The prefix never sees the suffix, so it is computed once per scene and reused
  for every denoising step and every rollout of that scene.
- **Suffix** (:class:`FlowHead`): one token per future waypoint carrying the noisy action x_t, a sinusoidal
  embedding of the flow time t and the intent embedding (8 intents + NULL). DIAL: "an intent embedding is added to
  the noisy-action/time suffix before the model predicts the flow velocity". Suffix tokens attend to each other and
  to the prefix (transformer decoder: self-attention, cross-attention, MLP).
- **Intent classifier** (:class:`IntentClassifier`): "a lightweight prefix classifier predicts the intent from the
  visual-state context" — an MLP on the mean-pooled prefix, logits [8].

Any module that maps an observation dict to prefix tokens [B, P, D] can replace :class:`SceneEncoder` (a pretrained
VLA backbone, say): samplers, losses and collectors only call :meth:`FlowPolicy.encode`,
:meth:`FlowPolicy.velocity` and :meth:`FlowPolicy.intent_logits`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import torch
import torch.nn.functional as F
from torch import nn

from dial_trl import keys
from dial_trl.intents import NUM_INTENTS
from dial_trl.policy.encoders import ImageEncoderSpec, make_image_encoder
from dial_trl.policy.normalizer import Normalizer
from dial_trl.precision import autocast, check_precision

Observation = Mapping[str, torch.Tensor]


def sinusoidal_embedding(t: torch.Tensor, dim: int, max_period: float = 100.0) -> torch.Tensor:
    """[*] times in [0, 1] → [*, dim] sin/cos features (periods from 1/max_period … 1 of the unit interval)."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, device=t.device, dtype=torch.float32) / half)
    angles = 2 * math.pi * max_period * t.float().unsqueeze(-1) * freqs / 2
    return torch.cat([torch.sin(angles), torch.cos(angles)], dim=-1)


class SceneEncoder(nn.Module):
    """Observation → prefix tokens [B, P, D] (P = grid² per image key + 2; grid 4 by default). Every camera gets its
    own image encoder of ``image_encoder``'s kind (:mod:`dial_trl.policy.encoders`; default the small CNN)."""

    def __init__(
        self,
        normalizer: Normalizer,
        *,
        image_keys: Sequence[str] = (keys.BEV,),
        dim: int = 128,
        depth: int = 2,
        heads: int = 4,
        dropout: float = 0.0,
        image_encoder: ImageEncoderSpec | None = None,
    ):
        super().__init__()
        self.normalizer = normalizer
        self.image_keys = tuple(image_keys)
        spec = image_encoder or ImageEncoderSpec()
        self.images = nn.ModuleDict({k.replace(".", "_"): make_image_encoder(spec, dim) for k in self.image_keys})
        self.camera_embedding = nn.Parameter(torch.randn(max(len(self.image_keys), 1), dim) * 0.02)
        self.ego = nn.Sequential(nn.Linear(keys.PAST_STEPS * keys.STATE_DIM + 1, dim), nn.SiLU(), nn.Linear(dim, dim))
        self.route = nn.Embedding(4, dim)
        layer = nn.TransformerEncoderLayer(dim, heads, 4 * dim, dropout, batch_first=True, norm_first=True)
        self.encoder = nn.TransformerEncoder(layer, depth, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(dim)

    def forward(self, obs: Observation) -> torch.Tensor:
        state = self.normalizer.normalize_state(obs[keys.STATE].float())
        speed = self.normalizer.normalize_speed(obs[keys.INIT_SPEED].float().reshape(state.shape[0], 1))
        tokens = [
            self.ego(torch.cat([state.flatten(1), speed], dim=-1)).unsqueeze(1),
            self.route(obs[keys.ROUTE].reshape(-1).long().clamp(0, 3)).unsqueeze(1),
        ]
        for i, k in enumerate(self.image_keys):
            tokens.append(self.images[k.replace(".", "_")](obs[k]) + self.camera_embedding[i])
        return self.norm(self.encoder(torch.cat(tokens, dim=1)))


#: How the adaLN suffix blocks compute (:meth:`FlowPolicy.set_kernels`): ``exact`` gives PyTorch's
#: ``nn.MultiheadAttention`` results bit for bit; ``fused`` lays the attention out batch-first and fuses the
#: modulation into ``addcmul`` — faster where gradients flow, and equal to ``exact`` to float rounding only.
KERNELS = ("exact", "fused")
#: The recipes' ``--kernels`` help.
KERNELS_HELP = (
    "flow-head attention and adaLN modulation kernels: 'exact' (nn.MultiheadAttention's numbers bit for bit, so "
    "committed runs and reports reproduce) or 'fused' (batch-first attention, addcmul modulation: faster training "
    "and replay, equal to 'exact' to float rounding only; dial_trl/policy/model.py, reports/perf.md)"
)


def check_kernels(kernels: str) -> str:
    if kernels not in KERNELS:
        raise ValueError(f"kernels must be one of {KERNELS}, got {kernels!r}")
    return kernels


def _module_decides(attn: nn.MultiheadAttention, query: torch.Tensor, kv: torch.Tensor) -> bool:
    """Whether to call the module itself: its fused inference path might apply (self-attention in eval mode with
    nothing requiring a gradient), or it is configured in a way :func:`multihead_attention` does not reproduce."""
    if not attn.batch_first or not attn._qkv_same_embed_dim or attn.bias_k is not None or attn.add_zero_attn:
        return True
    if kv is not query or attn.training or torch.is_autocast_enabled():
        return False
    return not (torch.is_grad_enabled() and (query.requires_grad or any(p.requires_grad for p in attn.parameters())))


def multihead_attention(
    attn: nn.MultiheadAttention, query: torch.Tensor, kv: torch.Tensor, *, kernels: str = "exact"
) -> torch.Tensor:
    """``attn(query, kv, kv, need_weights=False)[0]`` of a batch-first module without masks, with less memory
    traffic where gradients flow.

    ``kernels="exact"``: bit for bit PyTorch's result, outputs and gradients. PyTorch's general path packs the
    q/k/v projections into one ``.contiguous()`` copy and takes it apart with ``select``, whose backward
    zero-fills a buffer the size of all three projections for each of q, k and v; here the same packed copy is
    taken apart with ``unbind`` (one stack backward), and every matmul sees the same operands in the same
    (token-major) row order, so every reduction rounds as before (``tests/policy/test_attention.py``).

    ``kernels="fused"``: the projections stay batch-first and are split as strided views — no transposes or
    packed copies at all. The matmuls then reduce weight gradients over rows in another order: results agree with
    ``exact`` to float rounding (~1e-6 relative), not bit for bit.

    Where PyTorch would take its fused inference path (self-attention, eval mode, nothing requiring a gradient)
    the module is called in both modes, so inference decodes are unchanged.
    """
    check_kernels(kernels)
    if _module_decides(attn, query, kv):
        return attn(query, kv, kv, need_weights=False)[0]
    n, length, e = query.shape
    heads = attn.num_heads
    head_dim = e // heads
    weight, bias = attn.in_proj_weight, attn.in_proj_bias
    w_q, w_kv = weight.split([e, 2 * e])
    b_q, b_kv = bias.split([e, 2 * e]) if bias is not None else (None, None)
    dropout = attn.dropout if attn.training else 0.0
    if kernels == "fused":
        if kv is query:
            q, k, v = F.linear(query, weight, bias).view(n, length, 3, heads, head_dim).unbind(2)
        else:
            q = F.linear(query, w_q, b_q).view(n, length, heads, head_dim)
            k, v = F.linear(kv, w_kv, b_kv).view(n, kv.shape[1], 2, heads, head_dim).unbind(2)
        out = F.scaled_dot_product_attention(*(z.transpose(1, 2) for z in (q, k, v)), None, dropout)
        return F.linear(out.transpose(1, 2).reshape(n, length, e), attn.out_proj.weight, attn.out_proj.bias)

    def per_head(z: torch.Tensor) -> torch.Tensor:  # [S, N, E] → [N, H, S, head_dim], PyTorch's view chain
        s = z.shape[0]
        return z.view(s, n * heads, head_dim).transpose(0, 1).view(n, heads, s, head_dim)

    def split(proj: torch.Tensor, parts: int) -> tuple[torch.Tensor, ...]:
        # [S, N, parts·E] → parts × [N, H, S, head_dim] through PyTorch's contiguous [parts, S, N, E] layout, so
        # that the gradients land in the same memory order and reduce in the same order
        s = proj.shape[0]
        packed = proj.view(s, n, parts, e).permute(2, 0, 1, 3).contiguous()
        return tuple(per_head(z) for z in packed.unbind(0))

    q_in = query.transpose(1, 0)  # token-major, as PyTorch lays it out
    if kv is query:
        q, k, v = split(F.linear(q_in, weight, bias), 3)
    else:
        q = per_head(F.linear(q_in, w_q, b_q))
        k, v = split(F.linear(kv.transpose(1, 0), w_kv, b_kv), 2)
    out = F.scaled_dot_product_attention(q, k, v, None, dropout)
    out = F.linear(out.permute(2, 0, 1, 3).contiguous().view(length * n, e), attn.out_proj.weight, attn.out_proj.bias)
    return out.view(length, n, e).transpose(1, 0)


class AdaLNBlock(nn.Module):
    """A suffix block modulated by the conditioning (DiT's adaLN-Zero, as in pi0.5's action expert): from
    c = time + intent embedding, per-block shift/scale/gate of the self-attention, cross-attention (to the prefix)
    and MLP sub-layers, ``h ← h + g · f(LN(h)·(1 + s) + b)``. Gates start at zero, so each block starts as the
    identity and the intent acts on every layer rather than once at the input.

    ``kernels``: :data:`KERNELS` — ``fused`` also computes both multiply-adds with ``torch.addcmul`` (one rounding
    instead of two)."""

    def __init__(self, dim: int, heads: int, dropout: float = 0.0, *, kernels: str = "exact"):
        super().__init__()
        self.kernels = check_kernels(kernels)
        self.norms = nn.ModuleList([nn.LayerNorm(dim, elementwise_affine=False) for _ in range(3)])
        self.self_attn = nn.MultiheadAttention(dim, heads, dropout=dropout, batch_first=True)
        self.cross_attn = nn.MultiheadAttention(dim, heads, dropout=dropout, batch_first=True)
        self.mlp = nn.Sequential(nn.Linear(dim, 4 * dim), nn.GELU(), nn.Linear(4 * dim, dim))
        self.modulation = nn.Sequential(nn.SiLU(), nn.Linear(dim, 9 * dim))
        nn.init.zeros_(self.modulation[1].weight)
        nn.init.zeros_(self.modulation[1].bias)

    def forward(self, h: torch.Tensor, cond: torch.Tensor, prefix: torch.Tensor) -> torch.Tensor:
        mods = self.modulation(cond).unsqueeze(1).chunk(9, dim=-1)
        kernels = self.kernels
        for i, f in enumerate(
            (
                lambda z: multihead_attention(self.self_attn, z, z, kernels=kernels),
                lambda z: multihead_attention(self.cross_attn, z, prefix, kernels=kernels),
                self.mlp,
            )
        ):
            shift, scale, gate = mods[3 * i : 3 * i + 3]
            if kernels == "fused":
                h = torch.addcmul(h, gate, f(torch.addcmul(shift, self.norms[i](h), 1 + scale)))
            else:
                h = h + gate * f(self.norms[i](h) * (1 + scale) + shift)
        return h


#: How the flow head takes its conditioning (time + intent embedding): added to the action tokens once
#: (``additive``), additionally modulating every block (``adaln``), or that plus a separate intent token in the
#: suffix that every waypoint token attends to in every block (``adaln_token``).
CONDITIONINGS = ("additive", "adaln", "adaln_token")
#: The recommended conditioning and the default of the classes and of ``recipes/sft.py`` (adaLN-Zero: the intent
#: steers the flow head best; reports/notes/2026-12-17-intents-that-steer.md). Not in DIAL, whose VLA backbone is
#: not published at this level.
RECIPE_CONDITIONING = "adaln"


class FlowHead(nn.Module):
    """Suffix: (x_t [B, T, 2], t [B], intent [B], prefix [B, P, D]) → velocity [B, T, 2].

    The conditioning c = MLP(sinusoidal(t)) + E[intent] is added to every action token; with
    ``conditioning="adaln"`` it also modulates every block (:class:`AdaLNBlock`); ``"adaln_token"`` adds a
    separate intent token, E_tok[intent] (its own embedding, NULL included), in front of the waypoint tokens: the
    blocks' self-attention reads it at every layer, and it is dropped before the output layer.
    """

    def __init__(
        self,
        dim: int = 128,
        depth: int = 3,
        heads: int = 4,
        horizon: int = keys.FUTURE_STEPS,
        dropout: float = 0.0,
        *,
        conditioning: str = RECIPE_CONDITIONING,
    ):
        super().__init__()
        if conditioning not in CONDITIONINGS:
            raise ValueError(f"conditioning must be one of {CONDITIONINGS}, got {conditioning!r}")
        self.dim, self.conditioning = dim, conditioning
        self.action_in = nn.Linear(keys.WAYPOINT_DIM, dim)
        self.pos = nn.Parameter(torch.randn(horizon, dim) * 0.02)
        self.time_mlp = nn.Sequential(nn.Linear(dim, dim), nn.SiLU(), nn.Linear(dim, dim))
        self.intent = nn.Embedding(NUM_INTENTS + 1, dim)  # 0 … 7 and NULL = 8
        if conditioning == "additive":
            layer = nn.TransformerDecoderLayer(dim, heads, 4 * dim, dropout, batch_first=True, norm_first=True)
            self.decoder = nn.TransformerDecoder(layer, depth)
        else:
            self.blocks = nn.ModuleList([AdaLNBlock(dim, heads, dropout) for _ in range(depth)])
        if conditioning == "adaln_token":
            self.intent_token = nn.Embedding(NUM_INTENTS + 1, dim)
        self.out = nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, keys.WAYPOINT_DIM))

    def forward(self, x: torch.Tensor, t: torch.Tensor, intent: torch.Tensor, prefix: torch.Tensor) -> torch.Tensor:
        cond = self.time_mlp(sinusoidal_embedding(t, self.dim)) + self.intent(intent.reshape(-1).long())
        h = self.action_in(x) + self.pos + cond.unsqueeze(1)
        if self.conditioning == "additive":
            return self.out(self.decoder(h, prefix))
        extra = 0
        if self.conditioning == "adaln_token":
            h = torch.cat([self.intent_token(intent.reshape(-1).long()).unsqueeze(1), h], dim=1)
            extra = 1
        for block in self.blocks:
            h = block(h, cond, prefix)
        return self.out(h[:, extra:])


class IntentClassifier(nn.Module):
    """Mean-pooled prefix → intent logits [B, 8]."""

    def __init__(self, dim: int = 128):
        super().__init__()
        self.net = nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, dim), nn.SiLU(), nn.Linear(dim, NUM_INTENTS))

    def forward(self, prefix: torch.Tensor) -> torch.Tensor:
        return self.net(prefix.mean(dim=1))


class FlowPolicy(nn.Module):
    """Encoder + flow head + intent classifier + normalisation statistics (saved in the state dict).

    Example:
        >>> from dial_trl.policy.normalizer import Normalizer
        >>> policy = FlowPolicy(Normalizer.identity(), dim=32, encoder_depth=1, head_depth=1)
        >>> sum(p.numel() for p in policy.parameters()) > 0
        True
    """

    def __init__(
        self,
        normalizer: Normalizer,
        *,
        image_keys: Sequence[str] = (keys.BEV,),
        dim: int = 128,
        encoder_depth: int = 2,
        head_depth: int = 3,
        heads: int = 4,
        dropout: float = 0.0,
        encoder: nn.Module | None = None,
        conditioning: str = RECIPE_CONDITIONING,
        image_encoder: ImageEncoderSpec | None = None,
    ):
        super().__init__()
        self.normalizer = normalizer
        self.image_keys = tuple(image_keys)
        self.encoder = (
            encoder
            if encoder is not None
            else SceneEncoder(
                normalizer,
                image_keys=image_keys,
                dim=dim,
                depth=encoder_depth,
                heads=heads,
                dropout=dropout,
                image_encoder=image_encoder,
            )
        )
        self.head = FlowHead(dim, head_depth, heads, dropout=dropout, conditioning=conditioning)
        self.classifier = IntentClassifier(dim)
        self.precision = "fp32"

    @property
    def observation_keys(self) -> tuple[str, ...]:
        return (*keys.OBSERVATION_KEYS, *self.image_keys)

    def set_precision(self, precision: str) -> FlowPolicy:
        """``"fp32"`` (default) or ``"bf16"``: the network's matmuls under bf16 autocast, its outputs float32
        (:mod:`dial_trl.precision`). Not part of the state dict: a run's config sets it."""
        self.precision = check_precision(precision)
        return self

    @property
    def kernels(self) -> str:
        blocks = getattr(self.head, "blocks", None)
        return blocks[0].kernels if blocks else "exact"

    def set_kernels(self, kernels: str) -> FlowPolicy:
        """How the adaLN flow-head blocks compute (:data:`KERNELS`): ``"exact"`` (default; PyTorch's attention
        results bit for bit) or ``"fused"`` (faster training and replay, equal to float rounding only). Not part of
        the state dict: a run's config sets it. The additive head has no such blocks and ignores it."""
        check_kernels(kernels)
        for block in getattr(self.head, "blocks", ()):
            block.kernels = kernels
        return self

    def _run(self, module: nn.Module, *args: object) -> torch.Tensor:
        if self.precision == "fp32":
            return module(*args)
        first = args[0] if isinstance(args[0], torch.Tensor) else next(iter(args[0].values()))
        with autocast(first.device, self.precision):  # the inputs' device (a functional call has no parameters)
            return module(*args).float()

    def encode(self, obs: Observation) -> torch.Tensor:
        """Prefix tokens [B, P, D] for a flat batch of observations."""
        return self._run(self.encoder, obs)

    def velocity(self, prefix: torch.Tensor, x: torch.Tensor, t: torch.Tensor, intent: torch.Tensor) -> torch.Tensor:
        """Flow velocity in normalised action space; all inputs share the flat batch dimension."""
        return self._run(self.head, x, t, intent, prefix)

    def intent_logits(self, prefix: torch.Tensor) -> torch.Tensor:
        return self._run(self.classifier, prefix)
