"""The configuration of recipes/decisive.py: the decisive DIAL experiment on the three-split long-tail benchmark
(plan and rules: reports/notes/2026-12-24-decisive-experiment-plan.md). Every default is the committed design."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from dial_trl.policy.guidance import DEPLOYMENT_WEIGHT
from dial_trl.runtime.config import option

PRESETS_DIR = Path(__file__).resolve().parent / "configs" / "decisive"  # none yet: the defaults are the design
STAGES = ("sft", "premise", "pilot", "compare", "report")


@dataclasses.dataclass
class DecisiveConfig:
    stage: str = option(
        "report",
        "what to run: 'sft' (the SFT seed pairs), 'premise' (P1-P6 on the test split), 'pilot' (the grid and its "
        "rule), 'compare' (the four arms per seed), 'report' (assembled from the records alone)",
        choices=STAGES,
    )
    seeds: tuple[int, ...] = option((0,), "SFT seed pairs (and GRPO seeds: GRPO seed i starts from SFT seed i)")
    jobs: int = option(2, "trainings side by side, each with cpus // jobs torch threads", ge=1)
    data: str = option("datasets/highway_e2e_longtail3", "the benchmark build (built if missing)")
    dataset_preset: str = option("longtail-3split", "its build preset (dial_trl.benchmark.build.PRESETS)")
    runs_root: str = option("runs/decisive", "run directories, logs and the evaluation cache")
    out: str = option("reports/decisive", "the report folder: records/, the pilot's decision, report.md, figures")
    sft_preset: str = option("default", "recipes/sft.py preset of every SFT run (the recipe defaults)")
    grpo_preset: str = option("default", "recipes/grpo_multi_intent.py preset of every GRPO run (its defaults)")
    iterations: int = option(200, "GRPO iterations of every run (the plan: 200 first)", ge=1)
    pilot_lrs: tuple[float, ...] = option((2e-6, 5e-6, 1e-5), "the pilot's learning rates (the plan)", gt=0.0)
    pilot_rewards: tuple[str, ...] = option(
        ("main", "A"), "the pilot's training rewards: DIAL's shaped main and 'A', the standard RFS (DIAL Table 4)"
    )
    pilot_rollout_weights: tuple[float, ...] = option(
        (1.0, DEPLOYMENT_WEIGHT), "the pilot's rollout CFG weights for the intent arms (the plan)", ge=0.0
    )
    premise_n: int = option(128, "proposals per scene and strategy of the premise (tools/premise.py)", ge=16)
