"""The configuration of recipes/closed_loop.py: which policy drives the held-out closed-loop episodes, and how
(not in DIAL; metric definitions in docs/closed_loop.md)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from dial_trl.flow_time import NUM_STEPS
from dial_trl.intents import INTENT_NAMES
from dial_trl.policy.guidance import DEPLOYMENT_WEIGHT
from dial_trl.reproduce.closed_loop import POLICY_KINDS
from dial_trl.runtime.config import option

PRESETS_DIR = Path(__file__).resolve().parent / "configs" / "closed_loop"
VIDEO_FORMATS = ("gif", "mp4")


@dataclasses.dataclass
class ClosedLoopConfig:
    preset: str = option("default", "the preset this config started from (recorded, not read)")
    checkpoint: str = option("", "an SFT or GRPO checkpoint to drive with (implies --policy checkpoint)")
    policy: str = option("", "what drives: a checkpoint, or a reference policy", choices=("", *POLICY_KINDS))
    intent: str = option("", "force one intent for every plan (name or index; default: the classifier's)")
    cfg_weight: float = option(
        DEPLOYMENT_WEIGHT, "deployment CFG weight (not in DIAL: it states none; ordinary SFT decodes with 1)", ge=0.0
    )
    num_steps: int = option(NUM_STEPS, "ODE steps of the deployment decode (DIAL §4.1)", ge=1)
    episodes_per_scenario: int = option(17, "held-out episodes of each scenario (6 × 17 = 102 by default)", ge=1)
    scenarios: tuple[str, ...] = option((), "scenarios to drive (default: all six)")
    videos_per_scenario: int = option(1, "episodes recorded as video, per scenario (the first ones)", ge=0)
    video_format: str = option("gif", "video container", choices=VIDEO_FORMATS)
    rate_plans_every: int = option(4, "score the RFS of every n-th plan (4 = every 2 s; 0 = none)", ge=0)
    workers: int = option(2, "episode worker processes", ge=1)
    threads: int = option(1, "torch threads per worker", ge=1)
    out: str = option("", "output directory (default runs/closed_loop/<policy name>)")
    reference_cache: str = option(
        "runs/closed_loop/reference-cache", "cache of the demonstrator's reference tracks ('' = none)"
    )
    overwrite: bool = option(False, "start over when the output directory holds other settings")

    def check(self) -> list[str]:
        problems = []
        if self.checkpoint and self.policy not in ("", "checkpoint"):
            problems.append(
                f"--checkpoint drives with the checkpoint; it cannot be combined with --policy {self.policy}"
            )
        if not self.checkpoint and self.policy in ("", "checkpoint"):
            problems.append("give --checkpoint PATH, or --policy demonstrator|log_replay|constant_velocity|stand_still")
        if self.checkpoint and not Path(self.checkpoint).is_file():
            problems.append(f"--checkpoint {self.checkpoint}: no such file")
        if self.intent and not self.checkpoint:
            problems.append(f"--intent needs an intent-conditioned --checkpoint; the {self.policy} policy has none")
        if self.intent and parse_intent(self.intent) is None:
            problems.append(f"--intent {self.intent}: not one of {', '.join(INTENT_NAMES)} (or 0-7)")
        return problems


def parse_intent(text: str) -> int | None:
    if text.isdigit() and int(text) < len(INTENT_NAMES):
        return int(text)
    return INTENT_NAMES.index(text) if text in INTENT_NAMES else None
