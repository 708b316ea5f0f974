"""GRPO runs of reports that differ in one setting, side by side and paired by seed.

    python tools/compare_runs.py --variants whole=reports/window/whole w2=reports/window/w2 w1=reports/window/w1 \
        --strategies multi none --seeds 0 1 2 --out reports/window/README.md

Each variant is ``LABEL=REPORT_DIR``: a report written by ``recipes/report.py`` whose GRPO runs are
``<runs_root>/grpo/<prefix><strategy>-s<seed>`` (``--runs_root``; the prefix is the report's name and a dash unless
``--prefix LABEL=PREFIX`` says otherwise). Per run, from its ``metrics.jsonl``: the held-out peak (the best of its
held-out evaluations, the checkpoint selection rule), the full-pool RFS at that evaluation, the held-out RFS at the
last iteration, the held-out adherence of non-logged intents at the deployment weight at the last iteration, and
the median seconds per iteration spent collecting and updating; from the report: D1 at the last iteration (its
Table 3 row, mean ± std over seeds). Margins are against the first variant, per seed (same SFT model, same seed),
as mean ± standard error over seeds; a margin counts beyond two standard errors.
"""

from __future__ import annotations

from dial_trl.runtime.cli import interrupt_quietly  # isort: skip

interrupt_quietly("compare_runs")  # Ctrl-C while torch loads: one line, status 130 (dial_trl/runtime/cli.py)

import dataclasses
import json
import math
import re
import statistics
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from dial_trl.reproduce.claims import seed_margin  # noqa: E402
from dial_trl.reproduce.plots import mean_spread  # noqa: E402
from dial_trl.runtime.config import option, parse_config

HELD, FULL = "eval/rfs/held_out", "eval/rfs/full"
ADHERENCE = "eval/adherence/w1.5/non_logged"


def run_figures(run: Path) -> dict[str, float]:
    if not (run / "metrics.jsonl").is_file():
        raise SystemExit(f"[compare_runs] {run}: no such run (no metrics.jsonl); check --runs_root and --prefix")
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines() if line.strip()]
    evals = [r for r in rows if HELD in r]
    if not evals:
        raise SystemExit(f"[compare_runs] {run}: no held-out evaluation in metrics.jsonl")
    peak = max(evals, key=lambda r: r[HELD])
    train = [r for r in rows if "time/update_s" in r]
    return {
        "held peak": peak[HELD],
        "full RFS at peak": peak[FULL],
        "held at end": evals[-1][HELD],
        "non-logged adherence at end": evals[-1].get(ADHERENCE, math.nan),
        "collect s/it": statistics.median(r["time/collect_s"] for r in train),
        "update s/it": statistics.median(r["time/update_s"] for r in train),
    }


def report_d1(report: Path, strategy: str) -> str:
    """The D1 cell of a strategy's row in the Table 3 section of ``report/report.md`` ('' if absent)."""
    text = (report / "report.md").read_text()
    section = text.split("## Diversity", 1)[1].split("\n## ", 1)[0] if "## Diversity" in text else ""
    for line in section.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) > 2 and re.fullmatch(rf"{re.escape(strategy)}( \(.*\))?", cells[0]):
            return cells[1]
    return ""


def data_hash(run: Path) -> str | None:
    """The content hash of the data a run trained on (its last checkpoint's), None without a checkpoint."""
    from dial_trl.runtime.checkpoint import load_checkpoint

    last = run / "checkpoints" / "last.pt"
    return load_checkpoint(last).get("dataset_hash") if last.is_file() else None


def margin(xs: list[float], ys: list[float]) -> str:
    """Paired margin over seeds ± its standard error (:func:`dial_trl.reproduce.claims.seed_margin`)."""
    if len(xs) < 2 or any(math.isnan(v) for v in (*xs, *ys)):
        return "--"
    m, se = seed_margin(xs, ys, paired=True)
    return f"{m:+.3f} ± {se:.3f}{' *' if abs(m) > 2 * se else ''}"


@dataclasses.dataclass
class CompareRunsConfig:
    """Which runs tools/compare_runs.py pairs."""

    variants: tuple[str, ...] = option((), "LABEL=REPORT_DIR, the first is the baseline", required=True)
    prefix: tuple[str, ...] = option((), "LABEL=PREFIX of a variant's GRPO run directories")
    strategies: tuple[str, ...] = option(("multi", "none"), "GRPO recipes (--groups.strategy) compared")
    seeds: tuple[int, ...] = option((0, 1, 2), "seeds paired across the two reports")
    runs_root: Path = option(Path("runs"), "the runs directory the reports wrote")
    out: Path | None = option(None, "also write the tables here (markdown)")

    def check(self) -> list[str]:
        return [
            f"{given!r}: give LABEL=VALUE (e.g. whole=reports/window/whole)"
            for given in (*self.variants, *self.prefix)
            if "=" not in given or not given.split("=", 1)[0]
        ]


def main(argv: list[str] | None = None) -> None:
    args = parse_config(CompareRunsConfig, argv, description=__doc__)
    variants = dict(v.split("=", 1) for v in args.variants)
    prefixes = dict(v.split("=", 1) for v in args.prefix)
    figures: dict[tuple[str, str], list[dict[str, float]]] = {}
    hashes: dict[str, str] = {}
    for label, report in variants.items():
        prefix = prefixes.get(label, Path(report).name + "-")
        for strategy in args.strategies:
            runs = [args.runs_root / "grpo" / f"{prefix}{strategy}-s{seed}" for seed in args.seeds]
            figures[label, strategy] = [run_figures(r) for r in runs]
            hashes.update({str(r): h for r in runs if (h := data_hash(r)) is not None})
    if len(set(hashes.values())) > 1:
        listed = ", ".join(f"{r} ({h})" for r, h in hashes.items())
        raise SystemExit(f"[compare_runs] the runs trained on different data, so no margin pairs them: {listed}")
    base = next(iter(variants))
    names = list(next(iter(figures.values()))[0])
    lines = [
        f"GRPO seeds {', '.join(map(str, args.seeds))}; mean ± std over seeds, and each variant's margin over "
        f"{base} paired by seed (± standard error; * beyond two standard errors).",
        "",
    ]
    for strategy in args.strategies:
        lines += [f"**{strategy}**", "", "| | " + " | ".join(variants) + " |", "|---" * (len(variants) + 1) + "|"]
        for name in names:
            cells = [mean_spread([f[name] for f in figures[label, strategy]]) for label in variants]
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
            if name in ("held peak", "full RFS at peak", "held at end", "non-logged adherence at end"):
                ref = [f[name] for f in figures[base, strategy]]
                cells = ["--"] + [margin([f[name] for f in figures[v, strategy]], ref) for v in list(variants)[1:]]
                lines.append(f"| {name}, margin over {base} | " + " | ".join(cells) + " |")
        d1 = [report_d1(Path(variants[label]), strategy) or "--" for label in variants]
        lines += ["| D1 at end (m) | " + " | ".join(d1) + " |", ""]
    text = "\n".join(lines)
    print(text)
    if args.out:
        args.out.write_text(text + "\n")


if __name__ == "__main__":
    from dial_trl.runtime.cli import run_cli

    run_cli(main, "compare_runs")
