"""The decisive experiment's report, assembled from its committed records alone (:mod:`~dial_trl.reproduce.records`,
the pilot's decision, the premise files): ``write_experiment_report(folder)`` writes ``report.md`` and its figures
into ``folder`` (e.g. ``reports/decisive/``); nothing here trains or decodes.

Every margin is printed with its 95% interval: over seeds the Student-t interval on n − 1 degrees of freedom, and
the seeds × scenes bootstrap (:mod:`~dial_trl.reproduce.statistics`). A claim *holds* when both intervals lie above
0, is *reversed* when both lie below, and is otherwise *level* — then the report says whether the interval excludes
the paper's effect size. Checkpoints are the selected ones (best on the selection split) unless a column says
"end"; every figure is on the test split unless it says otherwise.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch

from dial_trl.policy.guidance import DEPLOYMENT_WEIGHT
from dial_trl.reproduce.experiment import ARMS, paired_gain, scene_scores
from dial_trl.reproduce.plots import markdown_table
from dial_trl.reproduce.records import check_parents, read_records
from dial_trl.reproduce.statistics import seeds_scenes_bootstrap, t_interval

#: The paper's effect sizes the verdicts are read against: multi − random single-intent (DIAL Table 2, RFS) and
#: DIAL's gain from RL (Δ RL, DIAL Table 1).
PAPER_MULTI_MINUS_RANDOM = 0.22
PAPER_DELTA_RL = 0.515
DECODE_LABELS = {
    "classifier": f"classifier, w = {DEPLOYMENT_WEIGHT:g} (DIAL)",
    "classifier_w1": "classifier, w = 1",
    "null": "NULL, w = 1",
    "oracle": f"logged intent, w = {DEPLOYMENT_WEIGHT:g}",
    "refit": f"refit classifier, w = {DEPLOYMENT_WEIGHT:g}",
}


def _f(x: float, digits: int = 3) -> str:
    return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:+.{digits}f}"


def _mean(xs: Sequence[float]) -> float:
    return sum(xs) / len(xs)


def interval_text(t: Mapping[str, float], boot: Mapping[str, float] | None = None) -> str:
    """``+m [t: lo, hi] [boot: lo, hi]`` (95%)."""
    out = f"{_f(t['mean'])} [t: {_f(t['low'])}, {_f(t['high'])}]"
    if boot is not None:
        out += f" [boot: {_f(boot['low'])}, {_f(boot['high'])}]"
    return out


def verdict(t: Mapping[str, float], boot: Mapping[str, float], paper: float | None = None) -> str:
    """The report's reading of one margin (module doc)."""
    lows, highs = [t["low"], boot["low"]], [t["high"], boot["high"]]
    if any(math.isnan(x) for x in lows + highs):
        return f"nominal (one seed: no t interval; scenes-only bootstrap [{_f(boot['low'])}, {_f(boot['high'])}])"
    if min(lows) > 0:
        return "holds"
    if max(highs) < 0:
        return "reversed"
    if paper is not None:
        return f"level; {'excludes' if max(highs) < paper else 'does not exclude'} the paper's {paper:+.3f}"
    return "level"


def _arm_records(records: Mapping[str, Mapping[str, Any]]) -> dict[str, dict[int, Mapping[str, Any]]]:
    out: dict[str, dict[int, Mapping[str, Any]]] = {}
    for r in records.values():
        if r["kind"] == "grpo" and r.get("stage") == "compare":
            out.setdefault(r["arm"], {})[int(r["seed"])] = r
    return out


def _sft_by_hash(records: Mapping[str, Mapping[str, Any]]) -> dict[str, Mapping[str, Any]]:
    return {r["checkpoints"]["last"]: r for r in records.values() if r["kind"] == "sft"}


def margin_table(per_seed: Mapping[int, tuple[Sequence[float], Sequence[float]]]) -> tuple[dict, dict]:
    """(t interval over seeds, seeds × scenes bootstrap) of ``b − a`` for per-seed per-scene score pairs."""
    seeds = sorted(per_seed)
    diffs = [[y - x for x, y in zip(*per_seed[s], strict=True)] for s in seeds]
    t = t_interval([_mean(d) for d in diffs])
    boot = seeds_scenes_bootstrap(torch.tensor(diffs, dtype=torch.float64))
    return t, boot


def arm_scores(rec: Mapping[str, Any], role: str, split: str = "test") -> list[float]:
    return scene_scores(rec, role, split, ARMS[rec["arm"]][2])


def start_scores(rec: Mapping[str, Any], sft: Mapping[str, Mapping[str, Any]], split: str = "test") -> list[float]:
    """The arm's SFT start under the arm's own deployed decode."""
    return scene_scores(sft[rec["parent"]["sha256"]], "last", split, ARMS[rec["arm"]][2])


def comparison_section(records: Mapping[str, Mapping[str, Any]]) -> list[str]:
    arms, sft = _arm_records(records), _sft_by_hash(records)
    if not arms:
        return [
            "## The comparison",
            "",
            "No comparison records yet (`python recipes/decisive.py --stage compare`).",
            "",
        ]
    lines = ["## The comparison (test split, 95% intervals)", ""]
    rows, gains = [], {}
    for arm in ARMS:
        if arm not in arms:
            continue
        by_seed = arms[arm]
        start = {s: start_scores(r, sft) for s, r in by_seed.items()}
        sel = {s: arm_scores(r, "selected") for s, r in by_seed.items()}
        end = {s: arm_scores(r, "last") for s, r in by_seed.items()}
        g_sel = margin_table({s: (start[s], sel[s]) for s in by_seed})
        g_end = margin_table({s: (start[s], end[s]) for s in by_seed})
        gains[arm] = g_sel
        rows.append(
            [
                f"`{arm}`",
                DECODE_LABELS[ARMS[arm][2]],
                len(by_seed),
                f"{_mean([_mean(v) for v in start.values()]):.3f}",
                f"{_mean([_mean(v) for v in sel.values()]):.3f}",
                interval_text(*g_sel),
                interval_text(*g_end),
                ", ".join(str(by_seed[s]["selected_iteration"]) for s in sorted(by_seed)),
            ]
        )
    header = [
        "arm",
        "deployed decode",
        "seeds",
        "SFT start",
        "selected",
        "gain (selected)",
        "gain (end)",
        "selected at",
    ]
    lines += [markdown_table(header, rows), ""]
    lines += claims(arms, sft, gains)
    return lines


def _pair(arms: Mapping[str, Mapping[int, Any]], a: str, b: str) -> dict[int, tuple[list[float], list[float]]]:
    seeds = sorted(set(arms.get(a, {})) & set(arms.get(b, {})))
    return {s: (arm_scores(arms[b][s], "selected"), arm_scores(arms[a][s], "selected")) for s in seeds}


def claims(arms: Mapping[str, Mapping[int, Any]], sft: Mapping[str, Any], gains: Mapping[str, tuple]) -> list[str]:
    """DIAL's claims, each with its margin, intervals and verdict (the plan's addendum, claims 1–4)."""
    lines = ["### DIAL's claims", ""]
    for arm, (t, boot) in gains.items():
        paper = PAPER_DELTA_RL if arm == "multi" else None
        lines.append(f"- GRPO improves `{arm}`'s deployed policy: {interval_text(t, boot)} — {verdict(t, boot, paper)}")
    for a, b, what, paper in (
        ("multi", "random", "multi-intent beats random single-intent (DIAL Table 2)", PAPER_MULTI_MINUS_RANDOM),
        ("multi", "none-intent", "the intent helps, same start (multi − none-intent)", None),
        ("multi", "none", "DIAL beats plain Flow-GRPO from ordinary SFT (DIAL Table 1)", None),
    ):
        pairs = _pair(arms, a, b)
        if not pairs:
            continue
        t, boot = margin_table(pairs)
        lines.append(f"- {what}: {interval_text(t, boot)} over {len(pairs)} seed(s) — {verdict(t, boot, paper)}")
    return [*lines, ""]


def decomposition_section(records: Mapping[str, Mapping[str, Any]]) -> list[str]:
    """The intent model's decodes (test split, seed means) at its SFT start and after each arm from it."""
    arms, sft = _arm_records(records), _sft_by_hash(records)
    starts = [r for r in sft.values() if r.get("model") == "intent" and r.get("decodes")]
    if not starts:
        return []
    decodes = list(DECODE_LABELS)

    def row(name: str, recs: Sequence[Mapping[str, Any]], role: str) -> list[str]:
        cells = [name, str(len(recs))]
        for d in decodes:
            vals = [_mean(scene_scores(r, role, "test", d)) for r in recs]
            cells.append(f"{_mean(vals):.3f}")
        acc = [_mean(r["decodes"][role]["test"]["accuracy/classifier"]) for r in recs]
        refit = [_mean(r["decodes"][role]["test"]["accuracy/refit"]) for r in recs]
        return [*cells, f"{100 * _mean(acc):.1f}% / {100 * _mean(refit):.1f}%"]

    rows = [row("intent SFT (start)", starts, "last")]
    for arm, (_, model, _) in ARMS.items():
        if model == "intent" and arm in arms:
            rows.append(row(f"`{arm}` (selected)", list(arms[arm].values()), "selected"))
    header = ["model", "seeds", *(DECODE_LABELS[d] for d in decodes), "classifier / refit accuracy"]
    lines = ["## The deployed decode, decomposed (test split, mean over seeds)", "", markdown_table(header, rows), ""]
    ordinary = [r for r in sft.values() if r.get("model") == "ordinary" and r.get("decodes")]
    if ordinary:
        score = _mean([_mean(scene_scores(r, "last", "test", "null")) for r in ordinary])
        lines += [f"Ordinary SFT (NULL, w = 1): {score:.3f} over {len(ordinary)} seed(s).", ""]
    return lines


def pilot_section(records: Mapping[str, Mapping[str, Any]], decision: Mapping[str, Any] | None, out: Path) -> list[str]:
    pilot = {r["name"]: r for r in records.values() if r.get("stage") == "pilot"}
    if not pilot:
        return ["## The pilot", "", "No pilot records yet (`python recipes/decisive.py --stage pilot`).", ""]
    sft = _sft_by_hash(records)
    rows = []
    for _, r in sorted(pilot.items()):
        start = scene_scores(sft[r["parent"]["sha256"]], "last", "held_out", ARMS[r["arm"]][2])
        g = paired_gain(start, scene_scores(r, "last", "held_out", ARMS[r["arm"]][2]))
        s = r["setting"]
        rows.append(
            [
                f"`{r['arm']}`",
                f"{s['lr']:g}",
                s["reward"],
                f"{s['rollout_cfg']:g}",
                f"{_mean(start):.3f}",
                f"{_f(g['mean'])} [{_f(g['low'])}, {_f(g['high'])}]",
                r["selected_iteration"],
            ]
        )
    header = ["arm", "lr", "reward", "rollout w", "start", "end-of-run gain (t95, 100 scenes)", "best at"]
    lines = ["## The pilot (selection split; seed 0)", "", markdown_table(header, rows), ""]
    if decision:
        a = decision["stage_a"]
        lines += [
            f"Rule A chose `{a['chosen']}`; the control {'learns' if a['control_learns'] else 'does not learn'} there "
            "(its interval " + ("excludes" if a["control_learns"] else "does not exclude") + " 0). Rule B chose "
            f"`{decision['stage_b']['chosen']}`. The comparison's setting: {decision['setting']}, "
            f"{decision['iterations']} iterations.",
            "",
        ]
    plot_pilot(pilot, out / "pilot_curves.png")
    lines += ["![pilot curves](pilot_curves.png)", ""]
    return lines


SMOOTH = 10  # iterations averaged per point of the training-diagnostic curves


def moving_mean(xs: Sequence[int], ys: Sequence[float | None], n: int) -> tuple[list[int], list[float]]:
    """Means of consecutive blocks of ``n`` points (the last block may be shorter), at each block's last x."""
    out_x, out_y = [], []
    for i in range(0, len(xs), n):
        block = [y for y in ys[i : i + n] if y is not None]
        if block:
            out_x.append(xs[min(i + n, len(xs)) - 1])
            out_y.append(sum(block) / len(block))
    return out_x, out_y


def _style(ax, title: str) -> None:  # noqa: ANN001 - a matplotlib Axes
    ax.set_title(title, fontsize=9)
    ax.set_xlabel("GRPO iteration")
    ax.grid(alpha=0.3)


def _save(plt, fig, path: Path, dpi: int) -> None:  # noqa: ANN001
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)


def plot_pilot(pilot: Mapping[str, Mapping[str, Any]], path: Path) -> None:
    """Selection RFS, rollout reward, k3 KL and clip fraction per pilot run against the iteration."""
    from dial_trl.reproduce.plots import _plt

    plt = _plt()
    fig, axes = plt.subplots(2, 2, figsize=(11, 7.5))
    panels = [
        (axes[0][0], "curves", "rfs/held_out", "selection RFS (deployed decode)"),
        (axes[0][1], "train", "train/rfs", f"standard RFS of the rollouts (RL-train; mean of {SMOOTH} iterations)"),
        (axes[1][0], "train", "train/kl_to_ref", f"k3 KL to the SFT policy per path (mean of {SMOOTH})"),
        (axes[1][1], "train", "train/clip_fraction", f"clip fraction (mean of {SMOOTH})"),
    ]
    for ax, part, key, title in panels:
        for name, r in sorted(pilot.items()):
            xs, ys = r[part]["iteration"], r[part][key]
            if part == "train":
                xs, ys = moving_mean(xs, ys, SMOOTH)
            ax.plot(xs, ys, lw=1, label=name.removeprefix("pilot-"))
        _style(ax, title)
    axes[0][0].legend(fontsize=6)
    _save(plt, fig, path, 120)


def plot_comparison(records: Mapping[str, Mapping[str, Any]], path: Path) -> bool:
    """Seed-mean deployed-decode RFS per arm on RL-train, selection and test against the iteration."""
    from dial_trl.reproduce.plots import _plt

    arms = _arm_records(records)
    if not arms:
        return False
    plt = _plt()
    fig, axes = plt.subplots(1, 3, figsize=(14, 4.2), sharey=False)
    for ax, key, title in zip(
        axes, ("rfs/rl_train", "rfs/held_out", "rfs/test"), ("RL-train", "selection", "test"), strict=True
    ):
        for arm, by_seed in arms.items():
            runs = list(by_seed.values())
            xs = runs[0]["curves"]["iteration"]
            ys = [_mean([r["curves"][key][i] for r in runs]) for i in range(len(xs))]
            ax.plot(xs, ys, marker="o", ms=2, label=f"{arm} ({len(runs)} seeds)")
        _style(ax, f"{title} RFS (deployed decode, seed mean)")
    axes[0].legend(fontsize=7)
    _save(plt, fig, path, 120)
    return True


def plot_comparison_diagnostics(records: Mapping[str, Mapping[str, Any]], path: Path) -> bool:
    """Seed-mean training diagnostics per arm (block means of :data:`SMOOTH` iterations): the rollout reward GRPO
    optimises, the standard RFS of the same rollouts, the k3 KL per path, the clip fraction, the ratio's spread and
    the gradient norm before clipping."""
    from dial_trl.reproduce.plots import _plt

    arms = _arm_records(records)
    if not arms:
        return False
    plt = _plt()
    keys_ = [
        ("train/reward", "rollout training reward"),
        ("train/rfs", "standard RFS of the rollouts (RL-train)"),
        ("train/kl_to_ref", "k3 KL to the SFT policy per path"),
        ("train/clip_fraction", "clip fraction"),
        ("train/ratio_std", "spread of the path ratio"),
        ("train/grad_norm", "gradient norm (before clipping)"),
    ]
    fig, axes = plt.subplots(2, 3, figsize=(15, 7.5))
    for ax, (key, title) in zip(axes.reshape(-1), keys_, strict=True):
        for arm, by_seed in arms.items():
            runs = list(by_seed.values())
            xs = runs[0]["train"]["iteration"]
            ys = [_mean([r["train"][key][i] or 0.0 for r in runs]) for i in range(len(xs))]
            bx, by = moving_mean(xs, ys, SMOOTH)
            ax.plot(bx, by, lw=1, label=f"{arm} ({len(runs)} seeds)")
        _style(ax, f"{title}, mean of {SMOOTH} iterations")
    axes[0][0].legend(fontsize=7)
    _save(plt, fig, path, 110)
    return True


def header_section(records: Mapping[str, Mapping[str, Any]]) -> list[str]:
    trained = sorted({seg.get("code", "not recorded") for r in records.values() for seg in r["machine"]["segments"]})
    commits = sorted({r["commit"] for r in records.values()})
    machines = sorted(
        {
            f"{seg['cpu']} ({seg['cpu_capability']}, {seg['threads']} thread(s))"
            for r in records.values()
            for seg in r["machine"]["segments"]
        }
    )
    data = sorted({str(r["data_hash"]) for r in records.values()})
    return [
        "# The decisive DIAL experiment",
        "",
        "Assembled from the records in `records/` alone by `python recipes/decisive.py --stage report`. Design, "
        "rules and claims: [`../notes/2026-12-24-decisive-experiment-plan.md`]"
        "(../notes/2026-12-24-decisive-experiment-plan.md) and its addendum, committed before the runs. "
        f"{len(records)} records; benchmark `longtail-3split` (content hash "
        f"{', '.join(f'`{d}`' for d in data)}); "
        f"trained with code {', '.join(f'`{c}`' for c in trained)}, recorded with "
        f"{', '.join(f'`{c}`' for c in commits)}; trainings on {'; '.join(machines)}.",
        "",
        "Intervals are 95%: `t` over seeds (n − 1 degrees of freedom), `boot` the seeds × scenes bootstrap; the "
        "pilot's are t intervals over the 100 selection scenes. Reproducing a record: "
        + next(iter(records.values()))["bit_exact"]
        + ".",
        "",
    ]


def premise_section(folder: Path) -> list[str]:
    files = sorted(folder.glob("premise-*.json"))
    if not files:
        return []
    from dial_trl.reproduce.premise import premise_markdown

    merged = None
    for f in files:
        r = json.loads(f.read_text())
        for seed in r["seeds"]:  # JSON keys are strings: K back to an integer
            for p in ("P3", "P4"):
                seed[p] = {int(k): v for k, v in seed[p].items()}
        merged = r if merged is None else {**merged, "seeds": [*merged["seeds"], *r["seeds"]]}
    return ["## The premise (test split, before any RL)", "", premise_markdown(merged), ""]


#: The markers of the generated block in ``findings.md``: the text between them is rewritten from the records on
#: every report, so the findings' figures are the report's; the prose around them is the authors'.
FINDINGS_BEGIN = "<!-- comparison: generated from records/ -->"
FINDINGS_END = "<!-- /comparison -->"


def _side(low: float, high: float) -> str:
    return "above 0" if low > 0 else "below 0" if high < 0 else "covering 0"


def _margin_words(t: Mapping[str, float], boot: Mapping[str, float]) -> str:
    """``+m (t [lo, hi], bootstrap [lo, hi]): t interval above 0, bootstrap covering 0``."""
    return (
        f"{_f(t['mean'])} (t [{_f(t['low'])}, {_f(t['high'])}], bootstrap [{_f(boot['low'])}, {_f(boot['high'])}]): "
        f"t interval {_side(t['low'], t['high'])}, bootstrap {_side(boot['low'], boot['high'])}"
    )


def findings_block(records: Mapping[str, Mapping[str, Any]]) -> list[str]:
    """The comparison's figures as the findings' bullets (test split, selected checkpoints, 95% intervals): each
    arm's gain over its SFT start, DIAL's three margins, the decode decomposition of the intent model and whether
    GRPO moved its conditional policy (the logged-intent decode). Empty without comparison records."""
    arms, sft = _arm_records(records), _sft_by_hash(records)
    if not arms:
        return []
    n = max(len(v) for v in arms.values())
    parts = []
    for arm in (a for a in ARMS if a in arms):
        by_seed = arms[arm]
        t, boot = margin_table({s: (start_scores(r, sft), arm_scores(r, "selected")) for s, r in by_seed.items()})
        parts.append(f"`{arm}` {_margin_words(t, boot)}")
    lines = [
        f"- **Each arm's gain over its own SFT start** (deployed decode, selected checkpoints, {n} seeds): "
        + "; ".join(parts)
        + "."
    ]
    for a, b, what, paper in (
        ("multi", "none-intent", "the intent helps, same start (multi − none-intent)", None),
        ("multi", "none", "DIAL against plain Flow-GRPO from ordinary SFT (multi − none, DIAL Table 1)", None),
        ("multi", "random", "multi − random (DIAL Table 2; the paper's +0.22)", PAPER_MULTI_MINUS_RANDOM),
    ):
        pairs = _pair(arms, a, b)
        if not pairs:
            continue
        t, boot = margin_table(pairs)
        line = f"- **{what}**: {_margin_words(t, boot)}"
        if paper is not None:
            inside = t["low"] <= paper <= t["high"]
            line += f" — the paper's {paper:+.2f} lies {'inside' if inside else 'outside'} the t interval"
        lines.append(line + ".")
    lines += _decomposition_words(arms, sft)
    return lines


def _decomposition_words(arms: Mapping[str, Mapping[int, Any]], sft: Mapping[str, Mapping[str, Any]]) -> list[str]:
    starts = {int(r["seed"]): r for r in sft.values() if r.get("model") == "intent" and r.get("decodes")}
    ordinary = {int(r["seed"]): r for r in sft.values() if r.get("model") == "ordinary" and r.get("decodes")}
    if not starts:
        return []

    def mean_of(recs: Sequence[Mapping[str, Any]], role: str, decode: str) -> float:
        return _mean([_mean(scene_scores(r, role, "test", decode)) for r in recs])

    intent = list(starts.values())
    dec = {d: mean_of(intent, "last", d) for d in DECODE_LABELS}
    acc = _mean([_mean(r["decodes"]["last"]["test"]["accuracy/classifier"]) for r in intent])
    refit_acc = _mean([_mean(r["decodes"]["last"]["test"]["accuracy/refit"]) for r in intent])
    text = (
        f"- **The decomposition** ({len(intent)} intent SFT starts): the deployed decode "
        f"(classifier, w = {DEPLOYMENT_WEIGHT:g}) scores "
        f"{dec['classifier']:.3f}, at w = 1 {dec['classifier_w1']:.3f}, the NULL decode {dec['null']:.3f}, the "
        f"logged intent {dec['oracle']:.3f}, a classifier refit on the RL-train frames {dec['refit']:.3f} (accuracy "
        f"{100 * refit_acc:.1f}% against the SFT classifier's {100 * acc:.1f}%)"
    )
    paired = sorted(set(starts) & set(ordinary))
    if paired:
        plain = mean_of([ordinary[s] for s in paired], "last", "null")
        text += f"; ordinary SFT scores {plain:.3f}."
        deficit = plain - dec["classifier"]
        if deficit > 0:
            text += f" The refit closes {100 * (dec['refit'] - dec['classifier']) / deficit:.0f}% of the intent "
            text += "model's deficit to ordinary SFT."
        t, boot = margin_table(
            {
                s: (
                    scene_scores(ordinary[s], "last", "test", "null"),
                    scene_scores(starts[s], "last", "test", "oracle"),
                )
                for s in paired
            }
        )
        text += f" The logged intent against ordinary SFT, seed by seed: {_margin_words(t, boot)}."
    lines = [text]
    moved = []
    for arm, (_, model, _) in ARMS.items():
        if model != "intent" or arm not in arms:
            continue
        t, boot = margin_table(
            {
                s: (
                    scene_scores(sft[r["parent"]["sha256"]], "last", "test", "oracle"),
                    scene_scores(r, "selected", "test", "oracle"),
                )
                for s, r in arms[arm].items()
            }
        )
        moved.append(f"`{arm}` {_margin_words(t, boot)}")
    if moved:
        lines.append(
            "- **Did GRPO move the conditional policy?** The logged-intent decode of each intent arm's selected "
            f"checkpoints against its SFT start ({dec['oracle']:.3f}): " + "; ".join(moved) + "."
        )
    return lines


def update_findings(path: str | Path, records: Mapping[str, Mapping[str, Any]]) -> bool:
    """Rewrite the generated block of a findings file (between :data:`FINDINGS_BEGIN` and :data:`FINDINGS_END`)
    from ``records``; a file without both markers is left as it is. Returns whether it was rewritten."""
    path = Path(path)
    if not path.exists():
        return False
    text = path.read_text()
    if FINDINGS_BEGIN not in text or FINDINGS_END not in text:
        return False
    head, rest = text.split(FINDINGS_BEGIN, 1)
    _, tail = rest.split(FINDINGS_END, 1)
    block = "\n".join(findings_block(records))
    path.write_text(f"{head}{FINDINGS_BEGIN}\n{block}\n{FINDINGS_END}{tail}")
    return True


def write_experiment_report(folder: str | Path) -> Path:
    """Write ``folder/report.md`` (and its figures) from ``folder/records/``, ``folder/pilot_decision.json`` and
    ``folder/premise-*.json``, and the generated block of ``folder/findings.md`` (:func:`update_findings`); returns
    the report's path. Refuses records whose GRPO parents are missing."""
    folder = Path(folder)
    records = read_records(folder / "records")
    if not records:
        raise ValueError(f"no records in {folder / 'records'}")
    check_parents(records)
    decision_file = folder / "pilot_decision.json"
    decision = json.loads(decision_file.read_text()) if decision_file.exists() else None
    lines = header_section(records)
    lines += premise_section(folder)
    lines += pilot_section(records, decision, folder)
    lines += comparison_section(records)
    lines += decomposition_section(records)
    if plot_comparison(records, folder / "comparison_curves.png"):
        lines += ["![comparison curves](comparison_curves.png)", ""]
    if plot_comparison_diagnostics(records, folder / "comparison_diagnostics.png"):
        lines += [
            "Training diagnostics of the same runs (RL-train rollouts; the reward is the standard RFS at the pilot's "
            "setting):",
            "",
            "![comparison diagnostics](comparison_diagnostics.png)",
            "",
        ]
    path = folder / "report.md"
    path.write_text("\n".join(lines).rstrip() + "\n")
    update_findings(folder / "findings.md", records)
    return path
