"""Closed-loop driving in highway-env: does a better open-loop RFS drive better? (not in DIAL)

    python recipes/closed_loop.py --checkpoint runs/grpo/multi/checkpoints/best.pt
    python recipes/closed_loop.py --policy demonstrator          # or log_replay, constant_velocity, stand_still
    python recipes/closed_loop.py --checkpoint PATH --intent lane_change_left   # one intent for every plan
    python recipes/closed_loop.py --preset smoke --policy stand_still           # < 60 s (tests)

For each of the six scenarios, held-out episodes (seeds the benchmark build never uses): the demonstrator drives
the first 4 s, then every 0.5 s the policy sees the dataset's observation (same builder as the frames), plans 5 s,
and a pure-pursuit + PI controller follows the first 0.5 s while IDM/MOBIL traffic reacts. Outputs in
runs/closed_loop/<name>/: episodes.jsonl (one line per episode, as they finish: a rerun continues), closed_loop.json
and closed_loop.md (per scenario and overall, mean ± standard error over episodes), videos/ (GIF per recorded
episode, the current plan in magenta). Metric definitions:
dial_trl/reproduce/closed_loop/metrics.py and docs/closed_loop.md.
"""

from __future__ import annotations

from dial_trl.runtime.cli import interrupt_quietly  # isort: skip

interrupt_quietly("closed_loop")  # Ctrl-C while torch loads: one line, status 130 (dial_trl/runtime/cli.py)

from dial_trl.runtime.threads import set_wait_policy  # isort: skip

set_wait_policy()  # before torch loads (dial_trl/runtime/threads.py)

import sys
from pathlib import Path

from dial_trl import keys
from dial_trl.reproduce.closed_loop import PolicySpec, closed_loop_episodes
from dial_trl.reproduce.closed_loop.results import policy_settings, run_closed_loop
from dial_trl.runtime.config import config_dict, parse_config
from dial_trl.runtime.policy_io import policy_from_checkpoint

# The recipes run from a checkout (not installed with dial_trl): its root makes `recipes.<name>` importable.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from recipes.configuration_closed_loop import PRESETS_DIR, ClosedLoopConfig, parse_intent  # noqa: E402


def default_name(cfg: ClosedLoopConfig) -> str:
    if cfg.checkpoint:
        p = Path(cfg.checkpoint)
        run = p.parent.parent.name if p.parent.name == "checkpoints" else p.parent.name
        name = f"{run}-{p.stem}"
    else:
        name = cfg.policy
    return name + (f"-{cfg.intent}" if cfg.intent else "") + ("" if cfg.preset == "default" else f"-{cfg.preset}")


def main(argv: list[str] | None = None) -> dict:
    cfg: ClosedLoopConfig = parse_config(ClosedLoopConfig, argv, presets_dir=PRESETS_DIR, description=__doc__)
    if cfg.checkpoint:  # a file that is no policy checkpoint, or one that reads cameras, fails here, not per episode
        policy, _ = policy_from_checkpoint(cfg.checkpoint)
        if tuple(policy.image_keys) != (keys.BEV,):
            raise SystemExit(
                f"[closed_loop] error: {cfg.checkpoint} reads {', '.join(policy.image_keys)}; the closed loop renders "
                f"the bird's-eye view ({keys.BEV}) only, so it drives checkpoints trained on the embedded benchmark"
            )
        del policy
    spec = PolicySpec(
        "checkpoint" if cfg.checkpoint else cfg.policy,
        checkpoint=cfg.checkpoint,
        intent=parse_intent(cfg.intent) if cfg.intent else None,
        cfg_weight=cfg.cfg_weight,
        num_steps=cfg.num_steps,
    )
    episodes = closed_loop_episodes(
        cfg.episodes_per_scenario, cfg.scenarios or None, videos_per_scenario=cfg.videos_per_scenario
    )
    out = Path(cfg.out or Path("runs") / "closed_loop" / default_name(cfg))
    ignored = ("workers", "threads", "out", "overwrite", "reference_cache")  # do not change the episodes
    settings = {k: v for k, v in config_dict(cfg).items() if k not in ignored} | {"policy": policy_settings(spec)}
    summary = run_closed_loop(
        spec,
        episodes,
        out,
        settings=settings,
        workers=cfg.workers,
        threads=cfg.threads,
        rate_plans_every=cfg.rate_plans_every,
        video_format=cfg.video_format,
        overwrite=cfg.overwrite,
        reference_dir=cfg.reference_cache or None,
    )
    print((out / "closed_loop.md").read_text())
    if summary["failed"] and summary["failed"] == summary["episodes"]:
        raise SystemExit(f"[closed_loop] error: every episode failed (listed above and in {out}/closed_loop.json)")
    if summary["failed"]:
        print(f"{summary['failed']} of {summary['episodes']} episodes failed (listed above and in closed_loop.json)")
    print(f"written to {out}/")
    return summary


if __name__ == "__main__":
    from dial_trl.runtime.cli import run_cli

    run_cli(main, "closed_loop")
