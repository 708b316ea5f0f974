"""A closed-loop evaluation run on disk: episodes as they finish, then the aggregate as JSON and Markdown.

``DIR/episodes.jsonl`` gets one line per finished episode (flushed as it finishes, so an interrupted evaluation
loses nothing: running it again with the same settings skips the episodes already there); ``DIR/settings.json``
records what the episodes depend on (a rerun with other settings refuses, naming them, unless told to start over);
``DIR/closed_loop.json`` and ``DIR/closed_loop.md`` hold the per-scenario and overall means ± standard errors,
and ``DIR/videos/`` the recorded episodes.
"""

from __future__ import annotations

import json
import math
import shutil
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from dial_trl.files import atomic_write_text
from dial_trl.reproduce.closed_loop.metrics import aggregate_by_scenario
from dial_trl.reproduce.closed_loop.policies import PolicySpec
from dial_trl.reproduce.closed_loop.runner import EpisodeSpec, iter_episodes

EPISODES_FILE = "episodes.jsonl"
SETTINGS_FILE = "settings.json"
SUMMARY_JSON = "closed_loop.json"
SUMMARY_MD = "closed_loop.md"

#: (metric, column title, scale, decimals) of the Markdown table.
TABLE_COLUMNS = (
    ("collision", "collision %", 100.0, 1),
    ("off_road", "off-road %", 100.0, 1),
    ("progress_m", "progress m", 1.0, 1),
    ("route_completion", "completion %", 100.0, 1),
    ("time_to_collision_s", "time to 1st collision s", 1.0, 2),
    ("min_ttc_s", "min TTC s", 1.0, 2),
    ("mean_abs_jerk", "|jerk| m/s³", 1.0, 2),
    ("mean_abs_lat_acc", "|lat. acc.| m/s²", 1.0, 2),
    ("plan_rfs", "plan RFS", 1.0, 3),
)


class ClosedLoopRunError(RuntimeError):
    """The output directory holds episodes made with other settings."""


def policy_settings(policy: PolicySpec) -> dict[str, Any]:
    """What a policy's episodes depend on, for :func:`run_closed_loop`'s ``settings``: the spec, and for a
    checkpoint the sha256 of its bytes (a retrained checkpoint at the same path is not the same policy)."""
    import dataclasses
    import hashlib

    out: dict[str, Any] = dataclasses.asdict(policy)
    if policy.checkpoint:
        h = hashlib.sha256()
        with open(policy.checkpoint, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
        out["checkpoint_sha256"] = h.hexdigest()
    return out


def _finite(v: Any) -> Any:
    """NaN/inf → None, recursively (standard JSON)."""
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, dict):
        return {k: _finite(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_finite(x) for x in v]
    return v


def _nan(v: Any) -> float:
    return math.nan if v is None else float(v)


def read_episodes(out_dir: str | Path) -> list[dict[str, Any]]:
    """The finished episodes of a run directory (a torn last line, from a kill, is ignored)."""
    path = Path(out_dir) / EPISODES_FILE
    out = []
    if path.exists():
        for line in path.read_text().splitlines():
            try:
                row = json.loads(line)
            except json.JSONDecodeError:
                continue
            out.append({k: (_nan(v) if k in _NUMERIC else v) for k, v in row.items()})
    return out


_NUMERIC = {m for m, *_ in TABLE_COLUMNS}


def cell(stats: Mapping[str, float], scale: float, decimals: int) -> str:
    mean, se = stats["mean"], stats["se"]
    if not math.isfinite(mean):
        return "–"
    txt = f"{scale * mean:.{decimals}f}"
    return txt + (f" ± {scale * se:.{decimals}f}" if math.isfinite(se) else "")


def markdown_table(metrics: Mapping[str, Mapping[str, Mapping[str, float]]]) -> str:
    """Rows: each scenario, then overall; cells mean ± standard error over episodes."""
    head = ["scenario", "episodes", *(title for _, title, _, _ in TABLE_COLUMNS)]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name in [*(n for n in metrics if n != "overall"), "overall"]:
        m = metrics[name]
        row = [f"**{name}**" if name == "overall" else name, str(m["episodes"]["n"])]
        row += [cell(m[k], s, d) for k, _, s, d in TABLE_COLUMNS]
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def run_closed_loop(
    policy: PolicySpec,
    episodes: Sequence[EpisodeSpec],
    out_dir: str | Path,
    *,
    settings: Mapping[str, Any],
    workers: int = 2,
    threads: int = 1,
    rate_plans_every: int = 4,
    video_format: str = "gif",
    overwrite: bool = False,
    progress: bool = True,
    reference_dir: str | Path | None = None,
) -> dict[str, Any]:
    """Evaluate ``policy`` on ``episodes`` into ``out_dir`` (module doc) and return the summary.

    ``settings``: everything the episodes depend on (policy, decode, episodes, rating), compared on a rerun."""
    from tqdm import tqdm

    out = Path(out_dir)
    settings = json.loads(json.dumps(_finite(dict(settings))))
    if out.exists() and (out / SETTINGS_FILE).exists():
        old = json.loads((out / SETTINGS_FILE).read_text())
        if old != settings and not overwrite:
            diff = sorted(k for k in {*old, *settings} if old.get(k) != settings.get(k))
            raise ClosedLoopRunError(
                f"{out} holds a closed-loop evaluation with other settings ({', '.join(diff)}); "
                "use another output directory, or --overwrite true to start it over"
            )
        if old != settings:
            shutil.rmtree(out)
    elif out.exists() and any(out.iterdir()) and not overwrite:
        raise ClosedLoopRunError(f"{out} exists and is not a closed-loop run; choose another output directory")
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / SETTINGS_FILE, json.dumps(settings, indent=2, sort_keys=True))
    done = {(e["scenario"], e["seed"]): e for e in read_episodes(out)}
    todo = [ep for ep in episodes if (ep.scenario, ep.seed) not in done]
    t0 = time.time()
    with (out / EPISODES_FILE).open("a") as f:
        results = iter_episodes(
            policy,
            todo,
            workers=min(workers, max(len(todo), 1)),
            threads=threads,
            rate_plans_every=rate_plans_every,
            video_dir=out / "videos",
            video_format=video_format,
            reference_dir=reference_dir,
        )
        bar = tqdm(results, total=len(todo), desc=f"closed loop {policy.label}", unit="ep", disable=not progress)
        for r in bar:
            f.write(json.dumps(_finite(r)) + "\n")
            f.flush()
            done[(r["scenario"], r["seed"])] = r
    rows = [done[(ep.scenario, ep.seed)] for ep in episodes]
    ok = [r for r in rows if "error" not in r]
    errors = [{"scenario": r["scenario"], "seed": r["seed"], "error": r["error"]} for r in rows if "error" in r]
    metrics = aggregate_by_scenario(ok)
    summary = {
        "policy": policy.label,
        "settings": settings,
        "episodes": len(rows),
        "failed": len(errors),
        "errors": errors,
        "metrics": metrics,
        "videos": sorted(r["video"] for r in ok if r.get("video")),
        "wall_s_this_call": time.time() - t0,
    }
    atomic_write_text(out / SUMMARY_JSON, json.dumps(_finite(summary), indent=2))
    md = [f"# Closed-loop evaluation: {policy.label}", "", markdown_table(metrics), ""]
    if errors:
        md += [
            f"{len(errors)} episode(s) failed:",
            *(f"- {e['scenario']} seed {e['seed']}: {e['error']}" for e in errors),
        ]
    atomic_write_text(out / SUMMARY_MD, "\n".join(md) + "\n")
    return summary
