"""Figures and markdown tables of the evaluation report (DIAL Figures 3–5, Tables 1–4)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from dial_trl import keys
from dial_trl.flow_time import NUM_STEPS
from dial_trl.intents import INTENT_NAMES, NUM_INTENTS
from dial_trl.policy.deployment import ode_decode
from dial_trl.policy.guidance import DEPLOYMENT_WEIGHT
from dial_trl.policy.model import FlowPolicy
from dial_trl.rewards.rfs import rater_feedback_score


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _finish(plt, fig, ax, path: Path, *, xlabel: str, ylabel: str, title: str) -> None:  # noqa: ANN001
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=140)
    plt.close(fig)


def plot_best_of_k(
    curves: Mapping[str, Sequence[float]],
    ks: Sequence[int],
    logged_rfs: float,
    path: Path,
    *,
    title: str = "Expected best-of-K standard RFS (held-out)",
    stderr: Mapping[str, Sequence[float]] | None = None,
    ylabel: str = "E[best-of-K RFS]",
    reference: str | None = None,
) -> None:
    """One line per curve against K, with the logged trajectory's line at ``logged_rfs`` (labelled ``reference``);
    with ``stderr`` (per K) a ±2 SE band around each curve."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    for name, ys in curves.items():
        style = "--" if name.startswith("sft-uncond") else "-"
        (line,) = ax.plot(list(ks)[: len(ys)], ys, style, marker="o", ms=3, label=name)
        if stderr and name in stderr:
            y, e = np.asarray(ys, dtype=float), 2 * np.asarray(stderr[name], dtype=float)
            ax.fill_between(list(ks)[: len(ys)], y - e, y + e, color=line.get_color(), alpha=0.12, lw=0)
    ax.axhline(logged_rfs, color="red", ls="--", lw=1.2, label=reference or f"logged ({logged_rfs:.2f})")
    ax.set_xscale("log", base=2)
    _finish(plt, fig, ax, path, xlabel="K (proposals per scene)", ylabel=ylabel, title=title)


def plot_curves(
    series: Mapping[str, tuple[Sequence[float], Sequence[float]]],
    path: Path,
    ylabel: str,
    title: str,
    *,
    xlabel: str = "GRPO iteration",
    logy: bool = False,
    styles: Mapping[str, Mapping[str, object]] | None = None,
) -> None:
    """One line per name: (x, y); ``styles[name]`` adds matplotlib line options (colour, line style)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for name, (x, y) in series.items():
        ax.plot(x, y, marker="o" if len(x) < 60 else None, ms=3, label=name, **dict((styles or {}).get(name, {})))
    if logy:
        ax.set_yscale("log")
    _finish(plt, fig, ax, path, xlabel=xlabel, ylabel=ylabel, title=title)


def plot_gallery(
    policy: FlowPolicy,
    pool: TensorDict,
    frames: Sequence[int],
    path: Path,
    *,
    cfg_weight: float = DEPLOYMENT_WEIGHT,
    num_steps: int = NUM_STEPS,
) -> None:
    """The eight intent-conditioned trajectories per frame on the BEV, with raters and each one's RFS."""
    from dial_trl.viz import plot_frame

    plt = _plt()
    sub = pool[torch.tensor(list(frames))]
    every = torch.arange(NUM_INTENTS).expand(len(frames), -1).contiguous()
    props = ode_decode(policy, sub, every, cfg_weight=cfg_weight, num_steps=num_steps)
    scores = rater_feedback_score(
        props, sub[keys.RATER_TRAJECTORIES], sub[keys.RATER_SCORES], sub[keys.INIT_SPEED].reshape(-1)
    ).score
    fig, axes = plt.subplots(1, len(frames), figsize=(4.6 * len(frames), 4.9), squeeze=False)
    for j, ax in enumerate(axes[0]):
        labels = [
            f"{INTENT_NAMES[c].replace('lane_change', 'lc')} {float(scores[j, c]):.1f}" for c in range(NUM_INTENTS)
        ]
        plot_frame(
            ax,
            sub[keys.BEV][j].numpy(),
            sub[keys.ACTION][j].numpy(),
            sub[keys.RATER_TRAJECTORIES][j].numpy(),
            rater_scores=sub[keys.RATER_SCORES][j].tolist(),
            proposals=[p.numpy() for p in props[j]],
            proposal_labels=labels,
            title=f"frame {frames[j]}: 8 intents (RFS)",
        )
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def mean_spread(values: Sequence[float], digits: int = 3) -> str:
    """'m ± s' over seeds (population std), or 'm' for one value."""
    v = np.asarray([x for x in values if x == x], dtype=float)
    if v.size == 0:
        return "n/a"
    return f"{v.mean():.{digits}f}" if v.size == 1 else f"{v.mean():.{digits}f} ± {v.std():.{digits}f}"


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[object]]) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(out)
