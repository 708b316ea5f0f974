"""recipes/report.py: which finished runs a report may reuse."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))


def _payload(script: str, args: list[str], progress: int) -> dict:
    from dial_trl.runtime.config import config_dict, parse_config
    from recipes.report import RECIPES

    cls, presets, _, field = RECIPES[script]
    return {"config": config_dict(parse_config(cls, args, presets_dir=presets)), field: progress}


def test_a_finished_run_longer_than_asked_is_not_reused(tmp_path):
    """A 40-step SFT run and a 2-iteration GRPO run are finished runs of another length than 30 steps and 1
    iteration: the report must not reuse them under the shorter commands (it did: only progress >= length was
    checked, and the length is a resume-overridable setting the settings check skips)."""
    from recipes.report import recipe_run

    for script, flag, asked, ran in (
        ("sft.py", "--optim.steps", 30, 40),
        ("grpo_multi_intent.py", "--optim.iterations", 1, 2),
    ):
        base = ["--preset", "smoke"]
        run, _ = recipe_run(script, tmp_path / script, [*base, flag, str(asked)])
        longer = _payload(script, [*base, flag, str(ran)], ran)
        assert run.done(longer)  # it did finish
        diff = run.differs(longer)
        assert list(diff) == [f"length ({'step' if script == 'sft.py' else 'iteration'}s)"], diff
        assert diff[next(iter(diff))] == (ran, asked)
        exact = _payload(script, [*base, flag, str(asked)], asked)
        assert run.differs(exact) == {}  # the run asked for is reused
