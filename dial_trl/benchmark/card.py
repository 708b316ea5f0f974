"""Dataset cards (README.md) for a benchmark build: features, units, counts, scenario mix, rater rules,
measured properties."""

from __future__ import annotations

import json
from pathlib import Path

from dial_trl import keys
from dial_trl.benchmark import bev, events, raters
from dial_trl.data import card_front_matter, features


def _features_table(labelled: bool) -> str:
    units = {
        "observation.state": "past ego states at 4 Hz, -3.75 ... 0 s: x, y (m), vx, vy (m/s), ax, ay (m/s^2)",
        "observation.init_speed": "ego speed at t = 0, m/s",
        "observation.route": "routing command: UNKNOWN=0, GO_STRAIGHT=1, GO_LEFT=2, GO_RIGHT=3",
        "observation.images.bev": "BEV raster 64x64, 1.25 m/px, ego at row 52 col 32 facing up; "
        "ch0 drivable, ch1 centrelines, ch2 agents (now 1.0, 1 s ago 0.4, ego 0.6)",
        "action": "logged future positions at 0.25 ... 5.0 s (4 Hz), m",
        "intent": "rule-derived intent of `action` (dial_trl.intents.Intent, 0-7)",
        "rater.trajectories": "three rater trajectories, 20 points each, m (padded as WOD-E2E)",
        "rater.scores": "rater labels 0-10",
    }
    rows = ["| feature | dtype | shape | meaning |", "|---|---|---|---|"]
    for k, spec in features({keys.BEV: (bev.BEV_SIZE, bev.BEV_SIZE)}, labelled=labelled).items():
        rows.append(f"| `{k}` | {spec['dtype']} | {tuple(spec['shape'])} | {units[k]} |")
    return "\n".join(rows)


def _split_line(split: dict[str, int]) -> str:
    if "test" in split:
        return (
            f"Split by `dial_trl.splits.split_pool` (split_seed 43): {split['rl_train']} RL-train / "
            f"{split['held_out']} selection (held-out: checkpoints are chosen here) / {split['test']} test (read only "
            "for the checkpoints so chosen)."
        )
    return (
        f"Split by `dial_trl.splits.split_sequences` (split_seed 43): {split['rl_train']} RL-train / "
        f"{split['held_out']} held-out."
    )


def write_card(root: Path, meta: dict) -> None:
    props = meta["properties"]
    cfg = meta["config"]
    p1 = _pct(props.get("another_maneuver_preferred"))
    p1_held = _pct(props.get("another_maneuver_preferred_held_out"))
    common = (
        "All positions are in the ego frame at t = 0 (+x forward, +y left), metres and seconds, as in WOD-E2E. "
        "Each LeRobot episode is one ~20 s highway-env sequence driven by a randomised IDM/MOBIL demonstrator; "
        "`meta/dial_sequences.json` maps episode_index to the sequence id (e.g. `hw-t00012`).\n"
    )
    body = f"""# dial_trl embedded benchmark (highway-env, WOD-E2E-shaped)

Built by `python tools/build_dataset.py` (benchmark version {meta["benchmark_version"]}, content hash
`{meta["content_hash"]}`, {meta["build_seconds"]} s). Config: `{json.dumps(cfg)}`.

{common}
## Datasets
- `train/`: {props["num_train_frames"]} frames from {props["num_train_sequences"]} sequences (every
  {cfg["frame_every_s"]} s with >= 4 s of past and 5 s of future). Scenarios: {props["train_scenarios"]}.
- `rfs_pool/`: {props["num_pool_frames"]} rater-labelled frames, one per sequence. Scenarios:
  {props["pool_scenarios"]}. {_split_line(props["pool_split"])}

## Features (train)
{_features_table(False)}

The pool adds `rater.trajectories` [3, 20, 2] and `rater.scores` [3].

## BEV
{bev.__doc__}
## Raters
{raters.__doc__}
## Measured properties
| property | value | target |
|---|---|---|
| standard RFS of the logged future (pool) | {props["logged_rfs"]:.3f} | 7.0-8.8 (WOD-E2E: 8.13) |
| logged trust-region rate | {props["logged_trust_region_rate"]:.1f}% | |
| pool frames whose raters span >= 2 intents | {100 * props["rater_intent_span_2plus"]:.1f}% | >= 40% |
| top-rated intent differs from logged | {100 * props["top_rater_intent_differs"]:.1f}% | >= 15% |
| mean rater score by rank | {props["rater_score_mean_by_rank"]} | |
| raters prefer another maneuver (premise P1) | {p1} (held-out {p1_held}) | long tail: >= 40% |

Training intent histogram: {props["train_intent_histogram"]} (target: every intent >= 2%).
Pool intent histogram: {props["pool_intent_histogram"]}.
"""
    body += _events_section(meta)
    tags = ["driving", "highway-env", "wod-e2e-shaped", "trajectory-prediction"]
    (root / "README.md").write_text(card_front_matter(tags, dataset=False) + body)
    for sub in ("train", "rfs_pool"):
        (root / sub / "README.md").write_text(card_front_matter(tags, dataset=True) + body)


def _pct(x: float | None) -> str:
    return "n/a" if x is None else f"{100 * x:.1f}%"


def _events_section(meta: dict) -> str:
    """The rare-event generators of a long-tail build, with their counts and premise per scenario."""
    props = meta["properties"]
    rows = {}
    for split in ("train", "rfs_pool"):
        for r in meta["sequences"].get(split, []):
            kind = r.get("style", {}).get("event")
            if kind is None:
                continue
            row = rows.setdefault(r["scenario"], {"train": 0, "rfs_pool": 0, "happened": 0})
            row[split] += 1
            row["happened"] += int(split == "rfs_pool" and kind != "none")
    if not rows:
        return ""
    p1, p2 = props.get("another_maneuver_preferred_by_scenario", {}), props.get("logged_rfs_by_scenario", {})
    lines = [
        "\n## Rare events\n",
        events.__doc__,
        "| scenario | train sequences | pool sequences | pool events that happened | P1 (pool) | P2 (pool) |",
        "|---|---|---|---|---|---|",
    ]
    for name, r in sorted(rows.items()):
        lines.append(
            f"| {name} | {r['train']} | {r['rfs_pool']} | {r['happened']} | {_pct(p1.get(name))} | "
            f"{p2.get(name, float('nan')):.3f} |"
        )
    routine = sorted(s for s in p1 if s not in rows)
    lines.append("")
    lines.append(
        "Routine scenarios in the pool: " + ", ".join(f"{s} P1 {_pct(p1[s])}, P2 {p2[s]:.3f}" for s in routine)
    )
    return "\n".join(lines) + "\n"
