"""Drive several checkpoints (and the reference policies) in the closed loop and compare them (not in DIAL).

    python tools/closed_loop_compare.py --checkpoints sft=runs/sft/default/checkpoints/last.pt \
        multi=runs/grpo/multi-s0/checkpoints/last.pt --episodes 4 --out reports/closed_loop

Writes OUT/report.md (the report's closed-loop table: mean ± standard error over episodes) and
OUT/closed_loop_vs_rfs.png (open-loop held-out RFS from each checkpoint's run, against closed-loop collision rate
and progress, with Pearson's r). Each policy's episodes live in <runs_root>/compare-<label>/ (resumable; see
recipes/closed_loop.py); a checkpoint whose file changed is driven again.
"""

from __future__ import annotations

from dial_trl.runtime.cli import interrupt_quietly  # isort: skip

interrupt_quietly("closed_loop_compare")  # Ctrl-C while torch loads: one line, status 130 (dial_trl/runtime/cli.py)

from dial_trl.runtime.threads import set_wait_policy  # isort: skip

set_wait_policy()

import dataclasses
from pathlib import Path

from dial_trl.runtime.config import option, parse_config


@dataclasses.dataclass
class ClosedLoopCompareConfig:
    """Which checkpoints tools/closed_loop_compare.py drives, and how long."""

    checkpoints: tuple[str, ...] = option((), "LABEL=PATH of each checkpoint to drive (none: the references only)")
    episodes: int = option(4, "episodes per scenario (six scenarios: 24 per policy)", ge=1)
    references: tuple[str, ...] = option(
        ("demonstrator", "constant_velocity", "stand_still"), "reference drivers run beside the policies"
    )
    workers: int = option(2, "episode worker processes", ge=1)
    runs_root: Path = option(Path("runs/closed_loop"), "where the episodes are written")
    out: Path = option(Path("reports/closed_loop"), "where the comparison report is written")

    def check(self) -> list[str]:
        return [
            f"--checkpoints {item!r}: expected LABEL=PATH of an existing checkpoint"
            for item in self.checkpoints
            if not (item.partition("=")[1] and Path(item.partition("=")[2]).is_file())
        ]


def main(argv: list[str] | None = None) -> Path:
    args = parse_config(ClosedLoopCompareConfig, argv, description=__doc__)

    from dial_trl.reproduce.closed_loop import PolicySpec, closed_loop_episodes
    from dial_trl.reproduce.closed_loop_report import (
        closed_loop_section,
        drive,
        plot_rfs_vs_driving,
        rfs_driving_correlations,
    )

    pairs = []
    for item in args.checkpoints:
        label, _, path = item.partition("=")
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
