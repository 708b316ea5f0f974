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

import argparse
import json
import os
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")


def main() -> None:
    from dial_trl.flow_time import NUM_STEPS  # the default of --num-steps (DIAL §4.1)

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--intent", nargs="+", required=True, type=Path, help="intent SFT checkpoints, one per seed")
    p.add_argument("--ordinary", nargs="+", required=True, type=Path, help="ordinary SFT checkpoints, same seeds")
    p.add_argument("--n", type=int, default=128, help="proposals per scene and strategy (a multiple of 8)")
    p.add_argument("--num-steps", type=int, default=NUM_STEPS, help="ODE steps of every decode (DIAL §4.1)")
    p.add_argument("--cache", type=Path, default=Path("runs/eval-cache"), help="the report's evaluation cache")
    p.add_argument(
        "--split",
        choices=("held_out", "test"),
        default="held_out",
        help="pool split measured on: DIAL §4.1's held-out 100, or a build's test split (dial_trl.splits)",
    )
    p.add_argument("--json", type=Path, default=None, help="also write the premise figures to this JSON file")
    p.add_argument("--markdown", type=Path, default=None, help="also write the premise table to this markdown file")
    args = p.parse_args()
    if len(args.intent) != len(args.ordinary):
        raise SystemExit("give one ordinary SFT checkpoint per intent checkpoint (paired seeds)")
    if args.n % 8 or args.n < 16:
        raise SystemExit("--n must be a multiple of 8 and at least 16")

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
