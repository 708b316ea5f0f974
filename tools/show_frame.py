"""Render rater-labelled pool frames as PNG: the BEV, the logged future, the raters with their scores.

python tools/show_frame.py --bench datasets/highway_e2e --frames 0 5 17 --out docs/pool_frames.png
"""

from __future__ import annotations

from dial_trl.runtime.cli import interrupt_quietly  # isort: skip

interrupt_quietly("show_frame")  # Ctrl-C while torch loads: one line, status 130 (dial_trl/runtime/cli.py)

import dataclasses
import os

from dial_trl.runtime.config import option, parse_config

os.environ.setdefault("HF_HUB_OFFLINE", "1")


@dataclasses.dataclass
class ShowFrameConfig:
    """Which pool frames tools/show_frame.py draws."""

    bench: str = option("datasets/highway_e2e", "benchmark build directory")
    frames: tuple[int, ...] = option((0, 1, 2, 3), "pool frames drawn")
    out: str = option("pool_frames.png", "figure written")


def main(argv: list[str] | None = None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from dial_trl import keys
    from dial_trl.data import load_frames
    from dial_trl.intents import Intent, label_intents
    from dial_trl.rewards.rfs import rater_feedback_score
    from dial_trl.viz import plot_frame

    args = parse_config(ShowFrameConfig, argv, description=__doc__)
    pool = load_frames(os.path.join(args.bench, "rfs_pool"))
    f = pool.frames
    fig, axes = plt.subplots(1, len(args.frames), figsize=(4.4 * len(args.frames), 4.6), squeeze=False)
    for ax, i in zip(axes[0], args.frames, strict=True):
        rt, rs, v = f[keys.RATER_TRAJECTORIES][i], f[keys.RATER_SCORES][i], f[keys.INIT_SPEED][i]
        rfs = rater_feedback_score(f[keys.ACTION][i : i + 1], rt[None], rs[None], v).score
        ri = label_intents(rt, v.expand(3))
        seq = pool.sequence_ids[int(f[keys.EPISODE_INDEX][i])]
        title = (
            f"{seq}  v0={float(v):.1f} m/s  logged RFS {float(rfs):.2f}\n"
            f"logged: {Intent(int(f[keys.INTENT][i])).name.lower()}; raters: "
            + ", ".join(Intent(int(k)).name.lower() for k in ri).replace("lane_change", "lc")
        )
        plot_frame(
            ax, f[keys.BEV][i].numpy(), f[keys.ACTION][i].numpy(), rt.numpy(), rater_scores=rs.tolist(), title=title
        )
    fig.tight_layout()
    fig.savefig(args.out, dpi=150)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    from dial_trl.runtime.cli import run_cli

    run_cli(main, "show_frame")
