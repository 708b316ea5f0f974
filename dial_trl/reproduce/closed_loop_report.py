"""The report's closed-loop section: does a better open-loop RFS drive better?

Every policy the report compares — the demonstrator, constant velocity, stand still, SFT, ordinary SFT and each
GRPO recipe's last checkpoint — drives the same held-out closed-loop episodes
(:mod:`dial_trl.reproduce.closed_loop`). The table pools a recipe's episodes over its seeds (mean ± standard error over
episodes); the scatter puts every checkpoint's open-loop held-out RFS (deployment decode, from its run's last
evaluation) against its closed-loop collision rate and route progress, with Pearson's r over the checkpoints.
"""

from __future__ import annotations

import dataclasses
import math
import shutil
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from dial_trl.policy.guidance import DEPLOYMENT_WEIGHT
from dial_trl.reproduce.closed_loop import closed_loop_episodes
from dial_trl.reproduce.closed_loop.metrics import aggregate
from dial_trl.reproduce.closed_loop.policies import PolicySpec
from dial_trl.reproduce.closed_loop.results import TABLE_COLUMNS, cell, policy_settings, read_episodes, run_closed_loop
from dial_trl.reproduce.closed_loop.runner import EpisodeSpec
from dial_trl.reproduce.plots import markdown_table
from dial_trl.runtime.run_dir import CHECKPOINT_DIR, LAST


@dataclasses.dataclass
class ClosedLoopEntry:
    """One evaluated policy: its row label, the episodes it drove, and (checkpoints) its open-loop held-out RFS."""

    label: str
    episodes: list[dict[str, Any]]
    held_out_rfs: float | None = None
    failed: int = 0


def final_held_out_rfs(run_dir: Path) -> float | None:
    """The held-out RFS of a training run's last evaluation (its last checkpoint's open-loop score)."""
    from dial_trl.reproduce.run_metrics import HELD_OUT
    from dial_trl.runtime.metric_log import read_metrics

    if not (Path(run_dir) / "metrics.jsonl").exists():
        return None
    evals = [r for r in read_metrics(run_dir) if HELD_OUT in r]
    return float(evals[-1][HELD_OUT]) if evals else None


def drive(
    label: str,
    spec: PolicySpec,
    out_dir: Path,
    episodes: Sequence[EpisodeSpec],
    *,
    run_dir: Path | None = None,
    workers: int = 2,
    reference_dir: Path | None = None,
) -> tuple[ClosedLoopEntry, dict[str, Any]]:
    """Drive ``spec`` on ``episodes`` into ``out_dir`` (resumable; driven again when the checkpoint changed) →
    its :class:`ClosedLoopEntry` (with the open-loop RFS of ``run_dir``, the checkpoint's training run) and the
    run's summary."""
    per_scenario = max(sum(e.scenario == episodes[0].scenario for e in episodes), 1)
    summary = run_closed_loop(
        spec,
        episodes,
        out_dir,
        settings={"policy": policy_settings(spec), "episodes_per_scenario": per_scenario},
        workers=workers,
        overwrite=True,
        reference_dir=reference_dir,
    )
    eps = [e for e in read_episodes(out_dir) if "error" not in e]
    rfs = final_held_out_rfs(run_dir) if run_dir is not None else None
    return ClosedLoopEntry(label, eps, rfs, summary["failed"]), summary


def pearson(x: Sequence[float], y: Sequence[float]) -> float:
    """Pearson's correlation (NaN with fewer than three points or no spread)."""
    a, b = np.asarray(x, float), np.asarray(y, float)
    ok = np.isfinite(a) & np.isfinite(b)
    a, b = a[ok], b[ok]
    if len(a) < 3 or a.std() == 0 or b.std() == 0:
        return math.nan
    return float(np.corrcoef(a, b)[0, 1])


def driving_points(points: Sequence[ClosedLoopEntry]) -> tuple[list[ClosedLoopEntry], list[float], dict]:
    """The checkpoints with an open-loop RFS: (entries, their RFS, {"collision" %, "progress_m": values})."""
    pts = [p for p in points if p.held_out_rfs is not None and p.episodes]
    ys = {
        "collision": [100 * aggregate(p.episodes)["collision"]["mean"] for p in pts],
        "progress_m": [aggregate(p.episodes)["progress_m"]["mean"] for p in pts],
    }
    return pts, [float(p.held_out_rfs) for p in pts], ys


def rfs_driving_correlations(points: Sequence[ClosedLoopEntry]) -> dict[str, float]:
    """Pearson's r of open-loop held-out RFS with closed-loop collision rate and with progress."""
    _, x, ys = driving_points(points)
    return {k: pearson(x, v) for k, v in ys.items()}


def table_rows(rows: Mapping[str, Sequence[ClosedLoopEntry]]) -> list[list[str]]:
    """One row per label (episodes of all its entries pooled): overall mean ± standard error of each metric."""
    out = []
    for label, entries in rows.items():
        eps = [e for entry in entries for e in entry.episodes]
        m = aggregate(eps)
        failed = sum(entry.failed for entry in entries)
        out.append([label, f"{len(eps)}" + (f" (+{failed} failed)" if failed else "")])
        out[-1] += [cell(m[k], s, d) for k, _, s, d in TABLE_COLUMNS]
    return out


def plot_rfs_vs_driving(points: Sequence[ClosedLoopEntry], path: Path) -> dict[str, float]:
    """Scatter of open-loop held-out RFS vs closed-loop collision rate and progress; returns the two r values."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pts, x, ys = driving_points(points)
    r = {k: pearson(x, v) for k, v in ys.items()}
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, (key, title) in zip(
        axes, (("collision", "collision rate (%)"), ("progress_m", "progress (m)")), strict=True
    ):
        ax.scatter(x, ys[key], color="C0")
        for p, xi, yi in zip(pts, x, ys[key], strict=True):
            ax.annotate(p.label, (xi, yi), fontsize=7, xytext=(3, 3), textcoords="offset points")
        ax.set_xlabel("open-loop held-out RFS")
        ax.set_ylabel(f"closed loop: {title}")
        ax.set_title(f"Pearson r = {r[key]:.2f} over {len(pts)} checkpoints" if len(pts) > 2 else title)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return r


def closed_loop_section(
    rows: Mapping[str, Sequence[ClosedLoopEntry]],
    points: Sequence[ClosedLoopEntry],
    correlations: Mapping[str, float],
    *,
    episodes_per_scenario: int,
    videos: Sequence[str] = (),
) -> list[str]:
    """The Markdown of the section (the scatter is ``closed_loop_vs_rfs.png`` next to the report)."""
    if not rows:
        return []
    head = ["policy", "episodes", *(title for _, title, _, _ in TABLE_COLUMNS)]
    r_col, r_prog = correlations.get("collision", math.nan), correlations.get("progress_m", math.nan)
    lines = [
        "## Closed-loop driving (highway-env)",
        "",
        f"Each policy drives the same {episodes_per_scenario} held-out episodes per scenario (seeds no build uses): "
        "the demonstrator drives the first 4 s, then every 0.5 s the policy plans 5 s from the dataset's own "
        "observation and a pure-pursuit + PI controller follows the first 0.5 s while IDM/MOBIL traffic reacts; an "
        "episode ends at its duration or its first collision. Checkpoints decode as deployed (classifier intent + "
        f"CFG w = {DEPLOYMENT_WEIGHT:g}; NULL for ordinary SFT); GRPO rows: the last checkpoint, episodes pooled over "
        "seeds. Mean ± "
        "standard error over episodes; *plan RFS* scores the plans made in the loop against rater trajectories "
        "built by the benchmark's rule on the visited states. Definitions: `docs/closed_loop.md`.",
        "",
        markdown_table(head, table_rows(rows)),
        "",
        "![open-loop RFS vs closed-loop driving](closed_loop_vs_rfs.png)",
        "",
        f"Across the {sum(p.held_out_rfs is not None for p in points)} checkpoints, Pearson's r between open-loop "
        f"held-out RFS and closed-loop collision rate is {r_col:.2f}, and with progress {r_prog:.2f} "
        "(a handful of checkpoints from one SFT model: read r with its sample size in mind).",
        "",
    ]
    if videos:
        lines += ["Recorded episodes (the current plan in magenta):", ""]
        lines += [f"![{Path(v).stem}]({v})" for v in videos]
        lines.append("")
    return lines


def drive_report_policies(
    root: Path,
    prefix: str,
    sft_dirs: Mapping[str, Path],
    variants: Mapping[str, Sequence[Path]],
    out: Path,
    *,
    episodes_per_scenario: int,
    scenarios: Sequence[str] | None = None,
    strategies: Sequence[str] = (),
    workers: int = 2,
) -> dict[str, Any]:
    """Drive every policy a report compares in the closed loop: the three reference drivers, the intent and the
    ordinary SFT models (``sft_dirs`` 'intent' and 'uncond') and the GRPO runs of ``variants`` named in
    ``strategies`` (resumable run directories ``root/<prefix><slug>``, the reference tracks cached beside ``root``;
    a changed checkpoint is driven again) → the closed-loop fields of
    :class:`dial_trl.reproduce.report.ReportInputs` (none when ``episodes_per_scenario`` is 0). The multi-intent
    seed-0 run's first episode per scenario is recorded; its videos are copied to ``out/closed_loop/``."""
    if not episodes_per_scenario:
        return {}
    episodes = closed_loop_episodes(episodes_per_scenario, scenarios or None)
    recorded = closed_loop_episodes(episodes_per_scenario, scenarios or None, videos_per_scenario=1)
    policies = [(k, [(k, PolicySpec(k), None)]) for k in ("demonstrator", "constant_velocity", "stand_still")]
    for label, kind in (("SFT", "intent"), ("ordinary SFT", "uncond")):
        d = sft_dirs[kind]
        policies.append((label, [(f"sft-{kind}", PolicySpec("checkpoint", str(d / CHECKPOINT_DIR / LAST)), d)]))
    for name, dirs in variants.items():
        if name in strategies:
            runs = [(f"grpo-{d.name}", PolicySpec("checkpoint", str(d / CHECKPOINT_DIR / LAST)), d) for d in dirs]
            policies.append((name, runs))
    rows, points, videos = {}, [], []
    for label, runs in policies:
        for slug, spec, run_dir in runs:
            video = label == "multi" and slug.endswith("-s0")
            entry, summary = drive(
                label if len(runs) == 1 else f"{label} {slug[-2:]}",
                spec,
                root / f"{prefix}{slug}",
                recorded if video else episodes,
                run_dir=run_dir,
                workers=workers,
                reference_dir=root.parent / "reference-cache",
            )
            rows.setdefault(label, []).append(entry)
            if run_dir is not None:
                points.append(entry)
            if video:
                (out / "closed_loop").mkdir(exist_ok=True)
                for v in summary["videos"]:
                    shutil.copy2(v, out / "closed_loop" / Path(v).name)
                    videos.append(f"closed_loop/{Path(v).name}")
    return {
        "closed_loop_rows": rows,
        "closed_loop_points": points,
        "closed_loop_episodes": episodes_per_scenario,
        "closed_loop_videos": videos,
    }
