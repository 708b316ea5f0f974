"""Classifier-free guidance weights, fixed or intent-adaptive (DIAL §3.1; the adaptive rule is not in DIAL).

DIAL amplifies a driving intent c with classifier-free guidance (DIAL §3.1, "intent-conditioned CFG"):

    v̂(x, t | c, s) = v(x, t | ∅, s) + w · (v(x, t | c, s) − v(x, t | ∅, s)),

with one weight w for every request. A request the scene already implies (the logged maneuver, the classifier's
top intent) needs little amplification; a counterfactual one — "change lanes left" on a frame the model would
cruise — needs more, and a single w trades the two against each other: on the embedded benchmark a larger w
realises more of the feasible counterfactual intents but costs deployment RFS (the classifier's own intent
over-amplified; measured in reports/notes/2026-12-17-intents-that-steer.md). The
**intent-adaptive weight** spends guidance where the request departs from what the scene context predicts:

    w(c | s) = w₀ + α · (max_j p(j | s) − p(c | s)),

p the model's own intent classifier (softmax over the 8 intents). The classifier's top intent gets exactly w₀, so
the deployed decode (classifier intent) is unchanged by α; a request the classifier rates at probability 0 on a
scene it is sure of gets w₀ + α. α = 0 is ordinary CFG. The NULL intent needs no weight (its guided velocity is
v(x, t | ∅, s) for any w); it gets w₀.
"""

from __future__ import annotations

import torch

from dial_trl.intents import NUM_INTENTS

#: The CFG weight w of the deployment decode and of every "at the deployment weight" measurement. DIAL states no
#: weight; 1.5 realises most feasible counterfactual intents without costing deployment RFS on the embedded
#: benchmark (reports/notes/2026-12-17-intents-that-steer.md). Not in DIAL.
DEPLOYMENT_WEIGHT = 1.5

#: The slope α the recipes measure adherence at (``--eval.adherence_slopes``) and the report tables: of
#: α ∈ {0, 0.5, 0.75, 1, 1.25, 1.5}, the one with the most non-logged adherence on the RL-train pool frames of three
#: default SFT seeds at w₀ = 1.5 (not the held-out frames the report scores;
#: reports/notes/2026-12-17-intents-that-steer.md, set J). Not in DIAL.
ADAPTIVE_SLOPE = 0.75


def check_cfg_slope(cfg_slope: float) -> float:
    """``cfg_slope`` itself; ``ValueError`` unless it is finite and ≥ 0."""
    if not (cfg_slope >= 0.0 and cfg_slope != float("inf")):
        raise ValueError(f"the adaptive CFG slope is a finite number >= 0, got {cfg_slope}")
    return float(cfg_slope)


def adaptive_cfg_weight(
    logits: torch.Tensor, intents: torch.Tensor, cfg_weight: float, cfg_slope: float
) -> torch.Tensor:
    """Per-request CFG weights [N, K] for intents [N, K] (0 … 7, or 8 = NULL) on scenes with classifier ``logits``
    [N, 8]: ``cfg_weight + cfg_slope · (max_j p_j − p_c)`` (module doc), float32 on the logits' device."""
    check_cfg_slope(cfg_slope)
    if logits.shape[-1] != NUM_INTENTS or logits.dim() != 2:
        raise ValueError(f"logits must be [N, {NUM_INTENTS}], got {tuple(logits.shape)}")
    if intents.dim() != 2 or intents.shape[0] != logits.shape[0]:
        raise ValueError(f"intents must be [N, K] for N = {logits.shape[0]} scenes, got {tuple(intents.shape)}")
    intents = intents.to(logits.device).long()
    if bool(((intents < 0) | (intents > NUM_INTENTS)).any()):
        raise ValueError(f"intents must lie in 0 … {NUM_INTENTS} (NULL), got {intents.min()} … {intents.max()}")
    p = logits.float().softmax(-1)
    real = intents < NUM_INTENTS
    p_c = p.gather(1, torch.where(real, intents, torch.zeros_like(intents)))
    gap = torch.where(real, p.amax(-1, keepdim=True) - p_c, torch.zeros_like(p_c))
    return cfg_weight + cfg_slope * gap
