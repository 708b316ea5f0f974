"""Plots a person would rather look at than read: a frame's BEV with trajectories, RFS and score annotations."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

from dial_trl.benchmark.bev import ego_to_pixels

if TYPE_CHECKING:
    import matplotlib.axes

RATER_COLOURS = ("#2ca02c", "#ff7f0e", "#d62728")


def bev_to_rgb(bev: np.ndarray) -> np.ndarray:
    """[3, H, W] or [H, W, 3] BEV (uint8 or float) → an RGB picture: road grey, centrelines light, agents blue."""
    img = np.asarray(bev, dtype=np.float32)
    if img.shape[0] == 3:
        img = img.transpose(1, 2, 0)
    if img.max() > 1.0:
        img = img / 255.0
    rgb = np.full(img.shape[:2] + (3,), 0.97, dtype=np.float32)
    rgb[img[..., 0] > 0.5] = (0.55, 0.55, 0.58)
    rgb[img[..., 1] > 0.5] = (0.8, 0.8, 0.8)
    agents = img[..., 2]
    rgb[agents > 0.9] = (0.12, 0.35, 0.85)
    rgb[(agents > 0.3) & (agents <= 0.5)] = (0.6, 0.72, 0.95)
    rgb[(agents > 0.5) & (agents <= 0.7)] = (0.0, 0.0, 0.0)
    return rgb


def ego_to_image(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ego-frame points → (columns, rows) in BEV pixel coordinates, the raster's own grid
    (:func:`dial_trl.benchmark.bev.ego_to_pixels`)."""
    px = ego_to_pixels(np.asarray(xy, dtype=float))
    return px[..., 0], px[..., 1]


def plot_frame(
    ax: matplotlib.axes.Axes,
    bev: np.ndarray,
    logged: np.ndarray | None = None,
    raters: np.ndarray | None = None,
    *,
    rater_scores: Sequence[float] | None = None,
    proposals: Sequence[np.ndarray] = (),
    proposal_labels: Sequence[str] = (),
    title: str = "",
) -> None:
    """Draw one frame: BEV, logged future (black dashes), raters (coloured, with scores), proposals (thin)."""
    import matplotlib.pyplot as plt

    ax.imshow(bev_to_rgb(bev), interpolation="nearest")
    cmap = plt.get_cmap("tab10")
    for i, traj in enumerate(proposals):
        c, r = ego_to_image(traj)
        label = proposal_labels[i] if i < len(proposal_labels) else None
        ax.plot(c, r, "-", lw=1.2, color=cmap(i % 10), label=label, alpha=0.9)
    if raters is not None:
        for j, traj in enumerate(raters):
            c, r = ego_to_image(traj)
            score = f" {rater_scores[j]:.1f}" if rater_scores is not None else ""
            ax.plot(c, r, "o-", ms=2.5, lw=1.5, color=RATER_COLOURS[j % 3], label=f"rater {j + 1}{score}")
    if logged is not None:
        c, r = ego_to_image(logged)
        ax.plot(c, r, "k--", lw=1.5, label="logged")
    ax.set_xlim(-0.5, bev.shape[-1] - 0.5 if bev.shape[0] == 3 else bev.shape[1] - 0.5)
    ax.set_ylim(bev.shape[-2] - 0.5 if bev.shape[0] == 3 else bev.shape[0] - 0.5, -0.5)
    ax.set_xticks([])
    ax.set_yticks([])
    if title:
        ax.set_title(title, fontsize=8)
    ax.legend(fontsize=6, loc="lower left", framealpha=0.8)
