"""Drive several checkpoints (and the reference policies) in the closed loop and compare them (not in DIAL).

    python tools/closed_loop_compare.py sft=runs/sft/default/checkpoints/last.pt \
        multi=runs/grpo/multi-s0/checkpoints/last.pt --episodes 4 --out reports/closed_loop

Writes OUT/report.md (the report's closed-loop table: mean ± standard error over episodes) and
OUT/closed_loop_vs_rfs.png (open-loop held-out RFS from each checkpoint's run, against closed-loop collision rate
and progress, with Pearson's r). Each policy's episodes live in <runs-root>/<label>/ (resumable; see
recipes/closed_loop.py); a checkpoint whose file changed is driven again.
"""

from __future__ import annotations

from dial_trl.runtime.cli import interrupt_quietly  # isort: skip

interrupt_quietly("closed_loop_compare")  # Ctrl-C while torch loads: one line, status 130 (dial_trl/runtime/cli.py)

from dial_trl.runtime.threads import set_wait_policy  # isort: skip

set_wait_policy()

import argparse
from pathlib import Path


def main(argv: list[str] | None = None) -> Path:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("checkpoints", nargs="*", help="LABEL=PATH of each checkpoint to drive")
    p.add_argument("--episodes", type=int, default=4, help="episodes per scenario (default 4: 24 per policy)")
    p.add_argument(
        "--references",
        nargs="*",
        default=["demonstrator", "constant_velocity", "stand_still"],
        help="reference drivers run beside the policies",
    )
    p.add_argument("--workers", type=int, default=2, help="episode worker processes")
    p.add_argument("--runs-root", type=Path, default=Path("runs/closed_loop"), help="where the episodes are written")
    p.add_argument(
        "--out", type=Path, default=Path("reports/closed_loop"), help="where the comparison report is written"
    )
    args = p.parse_args(argv)

    from dial_trl.reproduce.closed_loop import PolicySpec, closed_loop_episodes
    from dial_trl.reproduce.closed_loop_report import (
        closed_loop_section,
        drive,
        plot_rfs_vs_driving,
        rfs_driving_correlations,
    )

    pairs = []
    for item in args.checkpoints:
        label, sep, path = item.partition("=")
        if not sep or not Path(path).is_file():
            p.error(f"{item!r}: expected LABEL=PATH of an existing checkpoint")
        pairs.append((label, PolicySpec("checkpoint", path), Path(path).parent.parent))
    pairs = [(r, PolicySpec(r), None) for r in args.references] + pairs
    episodes = closed_loop_episodes(args.episodes)
    rows, points = {}, []
    for label, spec, run_dir in pairs:
        entry, _ = drive(
            label,
            spec,
            args.runs_root / f"compare-{label}",
            episodes,
            run_dir=run_dir,
            workers=args.workers,
            reference_dir=args.runs_root / "reference-cache",
        )
        rows[label] = [entry]
        if run_dir is not None:
            points.append(entry)
    args.out.mkdir(parents=True, exist_ok=True)
    if points:
        plot_rfs_vs_driving(points, args.out / "closed_loop_vs_rfs.png")
    lines = closed_loop_section(rows, points, rfs_driving_correlations(points), episodes_per_scenario=args.episodes)
    held = [
        f"- `{label}`: `{spec.checkpoint}` (held-out RFS {entry[0].held_out_rfs})"
        for (label, spec, _), entry in zip(pairs, rows.values(), strict=True)
        if spec.checkpoint
    ]
    text = "\n".join(["# Closed-loop comparison", "", *lines, "Checkpoints:", "", *held, ""])
    (args.out / "report.md").write_text(text)
    print(text)
    return args.out / "report.md"


if __name__ == "__main__":
    from dial_trl.runtime.cli import run_cli

    run_cli(main, "closed_loop_compare")
