"""Intent adherence: does a decode conditioned on intent c actually drive maneuver c? (DIAL §1, §3.1, §4.3)

DIAL's mechanism rests on intent-conditioned CFG proposing *distinct maneuvers* that RFS can rank. This module
measures it. For each pool frame:

- the **feasible** intents are the intents of its real rater trajectories (:func:`dial_trl.intents.label_intents`;
  padded or unrated raters excluded) plus the logged intent (the frame's ``intent`` feature);
- the policy decodes *every* intent deterministically (ODE from zero noise, CFG weight w; the deployment decode
  of :func:`dial_trl.policy.deploy` with the intent forced), and each decode is labelled with the same rule;
- a decode *realises* its intent c when its label equals c.

Reported per CFG weight: the realised fraction over all feasible (frame, intent) pairs (``overall``), over the
logged intents (``logged``), over the feasible non-logged ones (``non_logged``: counterfactual maneuvers the scene
allows), per intent (over the frames where it is feasible), and the 8 × 8 requested × realised confusion counts
over all eight intents of every frame (feasible or not: what the model does when asked for anything).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping, Sequence

import torch
from tensordict import TensorDict

from dial_trl import keys
from dial_trl.flow_time import NUM_STEPS
from dial_trl.intents import INTENT_NAMES, NUM_INTENTS, implied_route, label_intents, rater_intents
from dial_trl.policy.deployment import intent_logits, ode_decode
from dial_trl.policy.guidance import DEPLOYMENT_WEIGHT, adaptive_cfg_weight, check_cfg_slope
from dial_trl.policy.model import FlowPolicy

#: The CFG weights of the adherence sweep: 1 (no guidance), the recipes' deployment weight, 2 and 3.
ADHERENCE_WEIGHTS = tuple(sorted({1.0, DEPLOYMENT_WEIGHT, 2.0, 3.0}))

#: ``decode(pool, intents [F, K], cfg_weight) -> trajectories [F, K, 20, 2]`` (metres); ``cfg_weight`` is a float,
#: or one weight per decode [F, K] when adherence is measured under the intent-adaptive weight.
Decoder = Callable[[TensorDict, torch.Tensor, "float | torch.Tensor"], torch.Tensor]


def feasible_intents(pool: TensorDict) -> torch.Tensor:
    """[F, 8] bool: the intents of each frame's real rater trajectories, plus its logged intent."""
    labels = rater_intents(pool[keys.RATER_TRAJECTORIES], pool[keys.INIT_SPEED])  # [F, R]
    f, r = labels.shape
    real = pool[keys.RATER_SCORES] >= 0
    mask = pool.get(keys.RATER_MASK, None)
    if mask is not None:
        real = real & mask.bool()
    out = torch.zeros(f, NUM_INTENTS, dtype=torch.bool)
    rows = torch.arange(f).repeat_interleave(r)
    out[rows[real.reshape(-1)], labels.reshape(-1)[real.reshape(-1)]] = True
    out[torch.arange(f), pool[keys.INTENT].reshape(-1).long()] = True
    return out


@dataclasses.dataclass
class Adherence:
    """Adherence at one CFG weight (fractions in [0, 1]; NaN where there is nothing to count)."""

    cfg_weight: float
    overall: float
    logged: float
    non_logged: float
    per_intent: dict[str, float]  # intent name → realised fraction where feasible
    confusion: torch.Tensor  # [8, 8] counts, requested (rows) × realised (columns), over all intents
    counts: dict[str, int]  # feasible pairs: overall, logged, non_logged
    cfg_slope: float = 0.0  # α of the intent-adaptive weight w + α·(max_j p_j − p_c); 0: the fixed weight w

    def to_state(self) -> dict:
        """Plain types and tensors (what ``torch.load(weights_only=True)`` reads back, e.g. from the eval cache)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_state(cls, state: Mapping) -> Adherence:
        return cls(**state)

    def metrics(self, prefix: str = "adherence") -> dict[str, float]:
        """Flat scalars for metrics.jsonl / W&B: ``<prefix>/w<w>/{overall,logged,non_logged,<intent>}``; under the
        intent-adaptive weight ``<prefix>-a<α>/w<w>/…`` (w the weight of the classifier's top intent)."""
        head = f"{prefix}{f'-a{self.cfg_slope:g}' if self.cfg_slope else ''}/w{self.cfg_weight:g}"
        out = {f"{head}/overall": self.overall, f"{head}/logged": self.logged, f"{head}/non_logged": self.non_logged}
        out.update({f"{head}/{name}": v for name, v in self.per_intent.items()})
        return out


def _fraction(hit: torch.Tensor, where: torch.Tensor) -> float:
    n = int(where.sum())
    return float((hit & where).sum()) / n if n else float("nan")


def adherence_from_labels(
    realised: torch.Tensor,
    feasible: torch.Tensor,
    logged: torch.Tensor,
    cfg_weight: float,
    decoded: torch.Tensor | None = None,
    *,
    cfg_slope: float = 0.0,
) -> Adherence:
    """Adherence from the realised labels [F, 8] of the decodes of intents 0 … 7, the feasible mask [F, 8] and the
    logged intents [F]. ``decoded`` [F, 8] marks the pairs that were decoded (default: all); the others'
    ``realised`` entries are ignored and stay out of the confusion matrix. Every fraction counts feasible pairs
    only, so it needs only those decoded."""
    f = realised.shape[0]
    requested = torch.arange(NUM_INTENTS).expand(f, -1)
    decoded = torch.ones_like(feasible) if decoded is None else decoded.bool()
    if (feasible & ~decoded).any():
        raise ValueError("every feasible (frame, intent) pair must be decoded")
    hit = (realised == requested) & decoded
    is_logged = torch.zeros_like(feasible)
    is_logged[torch.arange(f), logged.reshape(-1).long()] = True
    non_logged = feasible & ~is_logged
    confusion = torch.zeros(NUM_INTENTS, NUM_INTENTS, dtype=torch.long)
    confusion.index_put_(
        (requested[decoded], realised[decoded].long()),
        torch.ones(int(decoded.sum()), dtype=torch.long),
        accumulate=True,
    )
    return Adherence(
        cfg_weight=float(cfg_weight),
        overall=_fraction(hit, feasible),
        logged=_fraction(hit, is_logged),
        non_logged=_fraction(hit, non_logged),
        per_intent={name: _fraction(hit[:, i], feasible[:, i]) for i, name in enumerate(INTENT_NAMES)},
        confusion=confusion,
        counts={"overall": int(feasible.sum()), "logged": f, "non_logged": int(non_logged.sum())},
        cfg_slope=float(cfg_slope),
    )


def intent_adherence(
    policy: FlowPolicy | None,
    pool: TensorDict,
    *,
    cfg_weights: Sequence[float] = ADHERENCE_WEIGHTS,
    num_steps: int = NUM_STEPS,
    decode: Decoder | None = None,
    all_intents: bool = True,
    cfg_slope: float = 0.0,
    logits: torch.Tensor | None = None,
) -> dict[float, Adherence]:
    """Adherence of ``policy`` on the rater-labelled frames ``pool`` [F] at each CFG weight.

    ``decode`` replaces the policy's ODE decode (``policy`` may then be None), e.g. to evaluate another model's
    proposals or, in tests, a stub whose trajectories are known. ``all_intents`` decodes all eight intents of every
    frame, for the full 8 × 8 confusion matrix; with False only each frame's feasible intents are decoded (about
    3 of 8 on the benchmark): the same fractions at a third of the cost, and a confusion matrix of the feasible
    requests only — what the training evaluations use.

    ``cfg_slope`` α > 0 measures adherence under the intent-adaptive weight (:mod:`dial_trl.policy.guidance`):
    each w of ``cfg_weights`` is the weight of the classifier's top intent, and a request c is decoded with
    w + α·(max_j p_j − p_c), p the softmax of ``logits`` [F, 8] (default: the policy's own classifier); the
    decode function then receives one weight per decode [F, K].
    """
    check_cfg_slope(cfg_slope)
    if cfg_slope > 0 and logits is None:
        if policy is None:
            raise ValueError("the intent-adaptive weight needs the classifier's logits or a policy that has them")
        logits = intent_logits(policy, pool)
    if decode is None:
        if policy is None:
            raise ValueError("intent_adherence needs a policy or a decode function")

        def decode(p: TensorDict, intents: torch.Tensor, w: float | torch.Tensor) -> torch.Tensor:
            return ode_decode(policy, p, intents, cfg_weight=w, num_steps=num_steps)

    f = pool.batch_size[0]
    feasible = feasible_intents(pool)
    logged = pool[keys.INTENT].reshape(-1)
    v = pool[keys.INIT_SPEED].reshape(-1)
    if all_intents:
        requested = torch.arange(NUM_INTENTS).expand(f, -1).contiguous()
        valid = torch.ones_like(requested, dtype=torch.bool)
    else:  # each frame's feasible intents first (argsort of a stable key), padded with its first one
        k = int(feasible.sum(-1).max())
        order = torch.argsort((~feasible).to(torch.int8), dim=-1, stable=True)[:, :k]
        valid = torch.gather(feasible, 1, order)
        requested = torch.where(valid, order, order[:, :1]).contiguous()
    decoded = torch.ones_like(feasible) if all_intents else feasible
    out = {}
    for w in cfg_weights:
        weight = adaptive_cfg_weight(logits, requested, float(w), cfg_slope) if cfg_slope > 0 else float(w)
        traj = decode(pool, requested, weight)  # [F, K, 20, 2]
        k = requested.shape[1]
        labels = label_intents(traj.reshape(f * k, keys.FUTURE_STEPS, 2), v.repeat_interleave(k)).reshape(f, k)
        realised = torch.full((f, NUM_INTENTS), -1, dtype=labels.dtype)
        rows = torch.arange(f)[:, None].expand_as(requested)
        realised[rows[valid], requested[valid]] = labels[valid]  # padded duplicates are not read
        out[float(w)] = adherence_from_labels(realised, feasible, logged, w, decoded, cfg_slope=cfg_slope)
    return out


def route_from_intent_decoder(policy: FlowPolicy, *, num_steps: int = NUM_STEPS) -> Decoder:
    """A :data:`Decoder` for :func:`intent_adherence` that decodes each request c with the routing command c implies
    (:func:`dial_trl.intents.implied_route`: GO_LEFT for turn left and U-turn, GO_RIGHT for turn right, the
    frame's own command otherwise; both CFG branches see it). A diagnostic, not the deployment decode: the gap to
    the plain decode is how much a turn request loses to a routing command that contradicts it."""

    def decode(pool: TensorDict, intents: torch.Tensor, cfg_weight: float | torch.Tensor) -> torch.Tensor:
        f, k = intents.shape
        obs = {name: pool[name].repeat_interleave(k, dim=0) for name in policy.observation_keys}
        route = obs[keys.ROUTE]
        obs[keys.ROUTE] = implied_route(intents.reshape(route.shape).to(route.dtype), route)
        weight = cfg_weight.reshape(f * k, 1) if isinstance(cfg_weight, torch.Tensor) else cfg_weight
        out = ode_decode(policy, obs, intents.reshape(f * k, 1), cfg_weight=weight, num_steps=num_steps)
        return out.reshape(f, k, *out.shape[2:])

    return decode


def adherence_metrics(results: Mapping[float, Adherence], prefix: str = "adherence") -> dict[str, float]:
    """All weights' :meth:`Adherence.metrics` in one dict."""
    return {k: v for a in results.values() for k, v in a.metrics(prefix).items()}


def console_summary(metrics: Mapping[str, float], cfg_weight: float) -> str:
    """One line of evaluation metrics: every non-adherence value, and adherence at ``cfg_weight`` only."""
    head = f"adherence/w{cfg_weight:g}/"
    shown = {
        k: v
        for k, v in metrics.items()
        if not k.startswith("adherence/") or k in (f"{head}logged", f"{head}non_logged")
    }
    return ", ".join(f"{k}={v:.3f}" for k, v in shown.items())


def plot_confusion(results: Mapping[str, Adherence], path: str, title: str = "Requested × realised intent") -> None:
    """One row-normalised 8 × 8 confusion matrix per entry of ``results`` (label → adherence), side by side."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(results), figsize=(4.4 * len(results), 4.4), squeeze=False)
    short = [
        n.replace("lane_change_", "lc_").replace("accelerate", "accel").replace("decelerate", "decel")
        for n in INTENT_NAMES
    ]
    for ax, (label, a) in zip(axes[0], results.items(), strict=True):
        m = a.confusion.double()
        m = m / m.sum(1, keepdim=True).clamp(min=1)
        ax.imshow(m.numpy(), vmin=0, vmax=1, cmap="Blues")
        for i in range(NUM_INTENTS):
            for j in range(NUM_INTENTS):
                if m[i, j] >= 0.05:
                    ax.text(
                        j,
                        i,
                        f"{m[i, j]:.2f}",
                        ha="center",
                        va="center",
                        fontsize=6,
                        color="white" if m[i, j] > 0.6 else "black",
                    )
        ax.set_xticks(range(NUM_INTENTS), short, rotation=60, fontsize=7)
        ax.set_yticks(range(NUM_INTENTS), short, fontsize=7)
        ax.set_xlabel("realised (label of the decode)")
        ax.set_ylabel("requested")
        ax.set_title(f"{label} (w = {a.cfg_weight:g})\nnon-logged feasible realised {a.non_logged:.0%}", fontsize=9)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=140)
    plt.close(fig)
