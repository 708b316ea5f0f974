"""The paper's claims read against the noise: seed margins (Table 2), paired scene margins (Figure 3), verdicts.

A margin counts only beyond two standard errors: over seeds for training outcomes (:func:`seed_margin`), over
held-out scenes for best-of-K ceilings (:func:`dial_trl.evaluation.best_of_k.paired_margin`). Otherwise the claim
is reported as *not resolved* (or, with one seed, as *nominal*), never as a finding. Each function returns one
Markdown bullet.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch

from dial_trl.evaluation.best_of_k import paired_margin
from dial_trl.reproduce.ceiling import CURVE_LABELS, PerScene
from dial_trl.reproduce.plots import mean_spread


def seed_margin(a: Sequence[float], b: Sequence[float], *, paired: bool = False) -> tuple[float, float]:
    """Difference of seed means ``mean(a) - mean(b)`` and its standard error ``sqrt(s_a²/n_a + s_b²/n_b)``
    (sample variances; NaN with fewer than two seeds on either side). ``paired``: seed i of ``a`` and of ``b``
    started from the same SFT seed, so the standard error is that of the per-seed differences, ``s_d/√n``."""
    if paired:
        if len(a) != len(b):
            raise ValueError(f"paired margins need as many seeds on both sides, got {len(a)} and {len(b)}")
        d = [x - y for x, y in zip(a, b, strict=True)]
        mu = sum(d) / len(d)
        var = sum((x - mu) ** 2 for x in d) / (len(d) - 1) if len(d) > 1 else float("nan")
        return mu, (var / len(d)) ** 0.5

    def mean_var(v: Sequence[float]) -> tuple[float, float]:
        mu = sum(v) / len(v)
        return mu, (sum((x - mu) ** 2 for x in v) / (len(v) - 1) if len(v) > 1 else float("nan"))

    (ma, va), (mb, vb) = mean_var(a), mean_var(b)
    return ma - mb, (va / len(a) + vb / len(b)) ** 0.5


def multi_intent_claim(multi: Sequence[float], others: Mapping[str, Sequence[float]], *, paired: bool = False) -> str:
    """DIAL's Table 2 claim (multi-intent GRPO beats every single-intent recipe) checked with the seed noise.

    With one seed there is no spread to compare against, so the verdict is nominal and says so.
    """
    n = min(len(multi), *(len(v) for v in others.values()))
    head = (
        f"- *Multi-intent GRPO beats every single-intent recipe* (held-out peak, {len(multi)} seed"
        f"{'s' if len(multi) > 1 else ''}): multi {mean_spread(multi)} — "
    )
    margins = {name: seed_margin(multi, v, paired=paired) for name, v in others.items()}
    if n < 2:
        closest = min(margins, key=lambda k: margins[k][0])
        d = margins[closest][0]
        return head + (
            f"**{'nominally holds' if d > 0 else 'nominally does not hold'}** (closest: {closest}, "
            f"margin {d:+.3f}); one seed has no spread to judge a margin by, so this is not a finding "
            "(the `full` preset runs three)."
        )
    beaten = [f"{k} {mean_spread(others[k])} ({d:+.3f} ± {se:.3f})" for k, (d, se) in margins.items() if d < -2 * se]
    tied = [f"{k} {mean_spread(others[k])} ({d:+.3f} ± {se:.3f})" for k, (d, se) in margins.items() if abs(d) <= 2 * se]
    wins = [f"{k} ({d:+.3f} ± {se:.3f})" for k, (d, se) in margins.items() if d > 2 * se]
    parts = []
    if beaten:
        parts.append("; ".join(beaten) + " beat it")
    if tied:
        parts.append("; ".join(tied) + " within the noise")
    if wins:
        parts.append("it beats " + ", ".join(wins))
    verdict = "does not hold here" if beaten else ("not shown here" if tied else "holds")
    return (
        head
        + f"**{verdict}**: "
        + "; ".join(parts)
        + f" (margin ± its standard error over {'paired ' if paired else ''}seeds; a margin counts beyond two "
        "standard errors)."
    )


#: Ceiling curves of models that use no intent (ordinary SFT, the Flow-GRPO control).
NO_INTENT_CURVES = ("uncond", "grpo_none")


def intents_help_claim(multi: Sequence[float], none: Sequence[float], *, paired: bool = False) -> str:
    """Does the intent help at all? Multi-intent GRPO (from the intent SFT model) against the plain Flow-GRPO
    control (``none``: the same GRPO from ordinary SFT, NULL intent), held-out peaks over seeds (``paired``: seed i
    of each started from SFT seed i of its model; the margin's standard error is the per-seed differences')."""
    d, se = seed_margin(multi, none, paired=paired)
    head = (
        f"- *The intent helps* (multi-intent GRPO vs plain Flow-GRPO on ordinary SFT, held-out peak): multi "
        f"{mean_spread(multi)}, none {mean_spread(none)} — "
    )
    if min(len(multi), len(none)) < 2:
        return head + (
            f"**nominally {'holds' if d > 0 else 'does not hold'}** (margin {d:+.3f}); one seed has no spread to "
            "judge a margin by, so this is not a finding."
        )
    verdict = "holds" if d > 2 * se else "does not hold here" if d < -2 * se else "not shown here"
    over = "paired seeds" if paired else "seeds"
    return head + f"**{verdict}** (margin {d:+.3f} ± {se:.3f} over {over}; it counts beyond two standard errors)."


def _short(curve: str) -> str:
    return CURVE_LABELS.get(curve, curve).split("/", 1)[-1]


def ceiling_claims(per_scene: PerScene, logged_scenes: torch.Tensor, ks: Sequence[int]) -> list[str]:
    """DIAL Figure 3's three claims from per-scene expected best-of-K (``per_scene``: curve id → K → [F]):
    ordinary SFT saturates below the logged trajectory; intent-CFG sampling crosses the logged line at small K;
    pooling over the eight intents lifts the ceiling."""
    from dial_trl.reproduce.ceiling import curve_means

    bok = curve_means(per_scene)
    logged = float(logged_scenes.mean())
    kmax = ks[-1]
    out = []

    def vs_logged(curve: str, k: int) -> tuple[float, float] | None:
        v = per_scene.get(curve, {}).get(k)
        return None if v is None else paired_margin(v, logged_scenes)

    def clear_cross(curve: str) -> int | None:  # first K clearly above the logged line
        return next((k for k in ks if (m := vs_logged(curve, k)) and m[0] > 2 * m[1]), None)

    if "uncond" in bok:
        m, se = vs_logged("uncond", kmax)
        verdict = (
            "**holds**"
            if m < -2 * se
            else f"**does not hold here** (clearly above from K = {clear_cross('uncond')})"
            if m > 2 * se
            else "**not resolved** (within two standard errors)"
        )
        out.append(
            f"- *SFT best-of-K saturates below the logged trajectory*: ordinary SFT reaches "
            f"{bok['uncond'][kmax]:.3f} at K = {kmax} against the logged {logged:.3f} (margin {m:+.3f} "
            f"± {se:.3f} over scenes) — {verdict}."
        )
    nominal = {c: next((k for k in ks if v[k] >= logged), None) for c, v in bok.items()}
    clear = {c: clear_cross(c) for c in bok}
    sft_k = clear.get("uncond")
    intent_curves = [c for c in bok if c not in NO_INTENT_CURVES]
    earlier = [_short(c) for c in intent_curves if clear[c] is not None and (sft_k is None or clear[c] < sft_k)]
    verdict = (
        f"**holds** for {', '.join(earlier)} (clearly above the logged line at a smaller K than ordinary SFT)"
        if earlier
        else "**does not hold here**: no intent strategy is clearly above the logged line earlier than ordinary SFT"
    )
    out.append(
        f"- *Intent-CFG sampling crosses the logged line at small K*: {verdict}. First K clearly above "
        "(margin beyond two standard errors) / at or above: "
        + ", ".join(f"{_short(c)} {clear[c] or 'never'} / {nominal[c] or 'never'}" for c in bok)
        + "."
    )
    pooled = per_scene.get("pooled", {}).get(kmax)
    if pooled is not None and "uncond" in per_scene:
        m, se = paired_margin(pooled, per_scene["uncond"][kmax])
        best_single = max((bok[c][kmax], c) for c in intent_curves if c != "pooled")
        verdict = "**holds**" if m > 2 * se else "**does not hold here**" if m < -2 * se else "**not resolved**"
        out.append(
            f"- *Pooling over the eight intents lifts the ceiling*: pooled {float(pooled.mean()):.3f} vs "
            f"ordinary SFT {bok['uncond'][kmax]:.3f} at K = {kmax} (margin {m:+.3f} ± {se:.3f} over "
            f"scenes) — {verdict} against SFT; the best single strategy "
            f"({_short(best_single[1])}) reaches {best_single[0]:.3f}."
        )
    return out
