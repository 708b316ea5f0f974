"""DIAL's premise on a benchmark, measured before any RL (DIAL §1, §4.2, Figures 1 and 3; dial_trl.evaluation.premise).

    python tools/premise.py --intent runs/sft/lt-s0/checkpoints/last.pt runs/sft/lt-s1/checkpoints/last.pt \
        --ordinary runs/sft/lt-uncond-s0/checkpoints/last.pt runs/sft/lt-uncond-s1/checkpoints/last.pt \
        --json premise.json --markdown premise.md

Intent and ordinary SFT checkpoints are paired by position (seed i with seed i); P1–P6 are defined in
dial_trl/reproduce/premise.py, the module behind the report's Premise section. Proposals are the report's cached
ODE decodes (the same cache as ``recipes/report.py`` under ``--cache``), so a report that ran first makes this
take seconds.
"""

from __future__ import annotations

from dial_trl.runtime.cli import interrupt_quietly  # isort: skip

interrupt_quietly("premise")  # Ctrl-C while torch loads: one line, status 130 (dial_trl/runtime/cli.py)

import dataclasses
import json
import os
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

from dial_trl.flow_time import NUM_STEPS  # noqa: E402
from dial_trl.runtime.config import option, parse_config  # noqa: E402


@dataclasses.dataclass
class PremiseToolConfig:
    """Which checkpoints tools/premise.py measures the premise of."""

    intent: tuple[Path, ...] = option((), "intent SFT checkpoints, one per seed", required=True)
    ordinary: tuple[Path, ...] = option((), "ordinary SFT checkpoints, same seeds", required=True)
    n: int = option(128, "proposals per scene and strategy (a multiple of 8)", ge=16)
    num_steps: int = option(NUM_STEPS, "ODE steps of every decode (DIAL §4.1)", ge=1)
    cache: Path = option(Path("runs/eval-cache"), "the report's evaluation cache")
    split: str = option(
        "held_out",
        "pool split measured on: DIAL §4.1's held-out 100, or a build's test split (dial_trl.splits)",
        choices=("held_out", "test"),
    )
    json: Path | None = option(None, "also write the premise figures to this JSON file")
    markdown: Path | None = option(None, "also write the premise table to this markdown file")

    def check(self) -> list[str]:
        out = [f"--n {self.n}: must be a multiple of 8 (one share per intent)"] if self.n % 8 else []
        if len(self.intent) != len(self.ordinary):
            out.append("give one --ordinary SFT checkpoint per --intent checkpoint (paired seeds)")
        return out


def main(argv: list[str] | None = None) -> None:
    args = parse_config(PremiseToolConfig, argv, description=__doc__)

    from dial_trl.reproduce.cache import EvalCache
    from dial_trl.reproduce.premise import measure_premise, premise_markdown

    try:
        result = measure_premise(
            args.intent, args.ordinary, EvalCache(args.cache), n=args.n, num_steps=args.num_steps, split=args.split
        )
    except ValueError as err:
        raise SystemExit(str(err)) from None
    text = premise_markdown(result)
    print(text)
    if args.json:
        args.json.write_text(json.dumps(result, indent=1))
    if args.markdown:
        args.markdown.write_text(text)


if __name__ == "__main__":
    from dial_trl.runtime.cli import run_cli

    run_cli(main, "premise")
