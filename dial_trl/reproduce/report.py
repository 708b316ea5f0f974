"""The evaluation report as Markdown: one function per section, each taking one :class:`ReportInputs`.

The inputs are plain data — run metrics, evaluation results, timings — gathered by ``recipes/report.py`` (or any
other driver); nothing here trains or decodes. Keys are identifiers (run names such as ``multi`` or
``reward-A``, curve ids from :data:`dial_trl.reproduce.ceiling.CURVE_LABELS`); display labels are looked up only
when a line is written. Sections: header, stage 1, intent adherence, the SFT ablation, main result (DIAL
Table 1), multi vs single intent (Table 2), reward ablation (Table 4), samples per intent (Figure 4), claims,
proposal ceiling (Figure 3), diversity (Table 3), closed-loop driving, training curves (Figure 5), gallery,
commands, wall time.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import torch

from dial_trl.evaluation.adherence import Adherence
from dial_trl.policy.guidance import DEPLOYMENT_WEIGHT
from dial_trl.reproduce.ceiling import CURVE_LABELS, PerScene, curve_means
from dial_trl.reproduce.claims import ceiling_claims, intents_help_claim, multi_intent_claim
from dial_trl.reproduce.closed_loop_report import (
    ClosedLoopEntry,
    closed_loop_section,
    plot_rfs_vs_driving,
    rfs_driving_correlations,
)
from dial_trl.reproduce.plots import markdown_table, mean_spread, plot_curves
from dial_trl.reproduce.premise import premise_markdown
from dial_trl.reproduce.run_metrics import HELD_OUT, Rows, last_eval, peak, seed_mean_curve, training_seconds
from dial_trl.rewards.rfs import REWARD_VARIANTS
from dial_trl.runtime.machine import describe_machine, machine_info

#: Diversity rows: identifier → display label (the RL variants are shown by their run names).
DIVERSITY_LABELS = {
    "sft_init": "SFT init (no RL)",
    "sft_uncond": "ordinary SFT (no RL; NULL, noise only)",
    "none": "none (Flow-GRPO control; NULL, noise only)",
}


@dataclasses.dataclass
class ReportInputs:
    """Everything a report shows. ``runs``: GRPO run name → one metrics row list per seed; ``layouts``: run name
    → (C, S) intents × samples per intent, read from each run's config; ``per_scene``: the proposal ceiling per
    curve id (empty without best-of-K); ``diversity``: id → metric → one value per seed."""

    name: str
    invocation: str
    seeds: Sequence[int]
    strategies: Sequence[str]
    best_of_k_samples: int
    sft_rows: dict[str, Rows]
    runs: dict[str, list[Rows]]
    layouts: dict[str, tuple[int, int]]
    diversity: dict[str, dict[str, list[float]]]
    per_scene: PerScene
    logged_scenes: torch.Tensor
    ks: Sequence[int]
    commands: Sequence[str]
    timings: dict[str, float | str]
    eval_seconds: dict[str, float]
    machines: dict[str, int]
    code_version: str = "unknown"
    generated: str = ""
    adherence: dict[str, list[dict[float, Adherence]]] = dataclasses.field(default_factory=dict)
    #: Closed-loop driving: table row label → its evaluated policies (seeds); the scatter's checkpoints.
    closed_loop_rows: dict[str, list[ClosedLoopEntry]] = dataclasses.field(default_factory=dict)
    closed_loop_points: list[ClosedLoopEntry] = dataclasses.field(default_factory=list)
    closed_loop_episodes: int = 0  # per scenario
    closed_loop_videos: list[str] = dataclasses.field(default_factory=list)  # paths relative to the report
    #: SFT ablation: row name → one metrics row list per seed ("default" first: the recipe's own
    #: settings), the arguments that define each row, and its D1 per seed.
    sft_ablation: dict[str, list[Rows]] = dataclasses.field(default_factory=dict)
    sft_ablation_args: dict[str, str] = dataclasses.field(default_factory=dict)
    sft_ablation_d1: dict[str, list[float]] = dataclasses.field(default_factory=dict)
    #: the wall-time table's job name of each row's seeds (e.g. ``sft-default-s1``; the report's own run is
    #: ``sft-intent``), so every ablation run shows its logged training time
    sft_ablation_jobs: dict[str, list[str]] = dataclasses.field(default_factory=dict)
    #: adherence under the intent-adaptive CFG weight (model id as ``adherence`` / SFT ablation row → per seed)
    adaptive: dict[str, list[Adherence]] = dataclasses.field(default_factory=dict)
    sft_adaptive: dict[str, list[Adherence]] = dataclasses.field(default_factory=dict)
    #: DIAL's premise before any RL (:func:`dial_trl.reproduce.premise.measure_premise`), None when not measured
    premise: dict[str, Any] | None = None
    #: GRPO seed i started from SFT seed i (of the intent and the ordinary model): claims use paired margins
    paired: bool = False
    #: what the report runs smaller than the full comparison, one phrase each (recipes/configuration_report.py)
    reductions: Sequence[str] = ()
    #: what the report ran on, for its title
    benchmark: str = "the embedded benchmark"
    #: logged training seconds of runs shown nowhere else (a paired report's SFT seeds > 0), by wall-time job name
    other_training_seconds: dict[str, float] = dataclasses.field(default_factory=dict)

    @property
    def logged(self) -> float:
        return float(self.logged_scenes.mean())


def header_section(inp: ReportInputs) -> list[str]:
    generated = inp.generated or time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    return [
        f"# DIAL on {inp.benchmark} — report `{inp.name}`",
        "",
        f"Generated {generated} by `{inp.invocation}` at commit "
        f"`{inp.code_version}`. Held-out = the 100-sequence hash split (split_seed 43) of the RFS pool. "
        f"Seeds: {list(inp.seeds)}. GRPO iterations and model sizes are reduced for 2 CPU cores: these "
        "numbers test the mechanisms, not the paper's absolute values.",
        "",
        f"Written on {describe_machine(machine_info())}; the trainings ran on "
        + "; ".join(f"{m} ({n} run segment{'s' if n > 1 else ''})" for m, n in inp.machines.items())
        + ". Runs are bit-exact on one machine, not across CPU instruction sets.",
        "",
        *([f"Reduced in this report: {'; '.join(inp.reductions)}.", ""] if inp.reductions else []),
    ]


def sft_section(inp: ReportInputs) -> list[str]:
    rows = []
    for kind, metrics in inp.sft_rows.items():
        ev = last_eval(metrics)
        rows.append(
            [
                f"SFT {kind}",
                f"{ev[HELD_OUT]:.3f}",
                f"{ev['eval/rfs/full']:.3f}",
                f"{ev['eval/tr/held_out']:.1f}%",
                f"{ev['eval/intent/accuracy']:.3f}",
                f"{ev['eval/rfs/best_of_8_held_out']:.3f}",
            ]
        )
    return [
        "## Stage 1 (deployment decode: classifier intent → ODE with CFG; the baseline decodes with NULL)",
        "",
        markdown_table(["model", "held RFS", "full RFS", "TR (held)", "intent acc.", "best-of-8 (held)"], rows),
        "",
        "![sft loss](sft_loss.png)",
        "",
    ]


def adherence_section(inp: ReportInputs) -> list[str]:
    """Does a decode conditioned on intent c drive maneuver c? (DIAL's premise; ``dial_trl.evaluation.adherence``)"""
    if not inp.adherence:
        return []
    weights = sorted(next(iter(inp.adherence.values()))[0])
    labels = {"sft_init": "SFT init (no RL)"}
    rows, per = [], []
    adaptive = _adaptive_label(inp.adaptive)
    for name, seeds in inp.adherence.items():
        dep = [a[DEPLOYMENT_WEIGHT] for a in seeds] if DEPLOYMENT_WEIGHT in seeds[0] else [a[weights[0]] for a in seeds]
        ada = inp.adaptive.get(name, [])
        rows.append(
            [
                labels.get(name, name),
                *[mean_spread([100 * a[w].non_logged for a in seeds], 1) for w in weights],
                mean_spread([100 * a.logged for a in dep], 1),
                mean_spread([100 * a.overall for a in dep], 1),
                *(
                    [mean_spread([100 * a.non_logged for a in ada], 1), mean_spread([100 * a.logged for a in ada], 1)]
                    if adaptive
                    else []
                ),
            ]
        )
        names = list(dep[0].per_intent)
        per.append(
            [labels.get(name, name), *[f"{100 * sum(a.per_intent[n] for a in dep) / len(dep):.0f}" for n in names]]
        )
    head = [
        "model",
        *[f"non-logged, w = {w:g}" for w in weights],
        f"logged (w = {DEPLOYMENT_WEIGHT:g})",
        f"all feasible (w = {DEPLOYMENT_WEIGHT:g})",
    ]
    if adaptive:
        head += [f"non-logged, {adaptive}", f"logged, {adaptive}"]
    return [
        "## Intent adherence",
        "",
        "For every held-out frame, each *feasible* intent (those of its rater trajectories, plus the logged one) is "
        "decoded deterministically (ODE from zero noise, CFG weight w) and the decode is labelled with the same "
        "rule as the data: the percentage that realise the requested intent. *Non-logged* intents are the "
        "counterfactual maneuvers the scene allows — what multi-intent groups need to be maneuver-diverse. "
        "GRPO rows: the last checkpoint (mean ± std over seeds)."
        + (
            f" *{adaptive}*: the intent-adaptive weight (dial_trl.policy.guidance) — a request c is decoded with "
            f"{DEPLOYMENT_WEIGHT:g} + α·(max_j p_j − p_c), p the model's own intent classifier, so the classifier's "
            f"top intent (what deployment decodes) keeps w = {DEPLOYMENT_WEIGHT:g} and counterfactual requests get "
            "more guidance; feasible intents only."
            if adaptive
            else ""
        ),
        "",
        markdown_table(head, rows),
        "",
        f"Per intent at w = {DEPLOYMENT_WEIGHT:g} (% realised where feasible; empty: never feasible):",
        "",
        markdown_table(["model", *names], [[r[0], *[v if v != "nan" else "" for v in r[1:]]] for r in per]),
        "",
        "![adherence confusion](adherence_confusion.png)",
        "",
    ]


#: The SFT recipe's targets at the deployment weight (not in DIAL): non-logged and logged adherence
#: (fractions), D1 (m: twice the 2.45 m of the first, additive-conditioning model) and the most RFS (held-out and
#: full pool) a variant may give up against the default recipe (reports/notes/2026-12-17-intents-that-steer.md).
SFT_TARGETS = {"non_logged": 0.80, "logged": 0.95, "d1": 4.9, "rfs_loss": 0.05}


def _adaptive_label(results: Mapping[str, Sequence[Adherence]]) -> str:
    """The column label of adherence under the intent-adaptive weight ("" when there is none)."""
    first = next((a for seeds in results.values() for a in seeds), None)
    return "" if first is None else f"adaptive (α = {first.cfg_slope:g})"


def _mean(values: Sequence[float]) -> float:
    v = [x for x in values if x == x]
    return sum(v) / len(v) if v else float("nan")


def _targets(non_logged: float, logged: float, d1: float, rfs_change: float) -> str:
    """ "all", or "missed: …" naming the :data:`SFT_TARGETS` these means miss (``rfs_change``: the lower of the
    held-out and full-pool RFS differences from the default row)."""
    missed = [
        label
        for label, value, target in (
            ("non-logged", non_logged, SFT_TARGETS["non_logged"]),
            ("logged", logged, SFT_TARGETS["logged"]),
            ("D1", d1, SFT_TARGETS["d1"]),
            ("RFS", rfs_change, -SFT_TARGETS["rfs_loss"]),
        )
        # 1e-9: a mean of 0.95, 0.94, 0.96 is 0.95 to round-off and meets 95%; NaN (no default row) never meets
        if not value >= target - 1e-9
    ]
    return "all" if not missed else "missed: " + ", ".join(missed)


def _eval_values(evs: list[dict] | None, key: str, scale: float = 1.0) -> list[float]:
    """``key`` of each evaluation in ``evs`` times ``scale`` (NaN where an evaluation lacks it)."""
    return [scale * e[key] if key in e else float("nan") for e in evs or []]


def _sft_ablation_row(
    inp: ReportInputs, name: str, evs: list[dict], *, base: list[dict] | None, weights: list[float], adaptive: str
) -> list[Any]:
    """One row of the SFT ablation table: its arguments, seeds, adherence per weight, D1, RFS, the change against
    the default row, the targets, and with ``adaptive`` the same under the intent-adaptive weight."""
    nl15 = _eval_values(evs, "eval/adherence/w1.5/non_logged")
    logged = _eval_values(evs, "eval/adherence/w1.5/logged")
    ada = inp.sft_adaptive.get(name, [])
    d1 = list(inp.sft_ablation_d1.get(name, []))
    held, full = _eval_values(evs, HELD_OUT), _eval_values(evs, "eval/rfs/full")
    d_held = _mean(held) - _mean(_eval_values(base, HELD_OUT)) if base else float("nan")
    d_full = _mean(full) - _mean(_eval_values(base, "eval/rfs/full")) if base else float("nan")
    rfs_change = min(d_held, d_full) if base else float("nan")
    ada_cells = []  # under the intent-adaptive weight: the same RFS and D1, its own adherence
    if adaptive and ada:
        ada_nl, ada_logged = [a.non_logged for a in ada], [a.logged for a in ada]
        ada_cells = [
            mean_spread([100 * x for x in ada_nl], 1),
            mean_spread([100 * x for x in ada_logged], 1),
            _targets(_mean(ada_nl), _mean(ada_logged), _mean(d1), rfs_change),
        ]
    elif adaptive:
        ada_cells = ["n/a"] * 3
    return [
        name,
        f"`{inp.sft_ablation_args.get(name, '')}`",
        len(evs),
        *[mean_spread(_eval_values(evs, f"eval/adherence/w{w:g}/non_logged", 100), 1) for w in weights],
        mean_spread([100 * x for x in logged], 1),
        mean_spread(d1, 2) if d1 else "n/a",
        mean_spread(held),
        mean_spread(full),
        f"{d_held:+.3f} / {d_full:+.3f}" if name != "default" else "--",
        _targets(_mean(nl15), _mean(logged), _mean(d1), rfs_change),
        *ada_cells,
    ]


def sft_ablation_section(inp: ReportInputs) -> list[str]:
    """What was tried to make the intent steer: every row's final evaluation (its own log: adherence
    per CFG weight, deployment RFS) and D1 of its final checkpoint, mean ± std over its seeds, against the targets."""
    if not inp.sft_ablation:
        return []
    finals = {name: [last_eval(r) for r in seeds] for name, seeds in inp.sft_ablation.items()}
    weights = sorted(
        {
            float(k.split("/")[2][1:])
            for evs in finals.values()
            for e in evs
            for k in e
            if k.startswith("eval/adherence/") and k.endswith("/non_logged")
        }
    )

    base = finals.get("default")
    adaptive = _adaptive_label(inp.sft_adaptive)
    rows = [
        _sft_ablation_row(inp, name, evs, base=base, weights=weights, adaptive=adaptive) for name, evs in finals.items()
    ]
    head = [
        "SFT row",
        "arguments",
        "seeds",
        *[f"non-logged, w = {w:g}" for w in weights],
        f"logged (w = {DEPLOYMENT_WEIGHT:g})",
        "D1 (m)",
        "held RFS",
        "full RFS",
        "Δ held / full vs default",
        "targets",
        *([f"non-logged, {adaptive}", f"logged, {adaptive}", f"targets, {adaptive}"] if adaptive else []),
    ]
    t = SFT_TARGETS
    return [
        "## SFT ablation: what makes the intent steer (not in DIAL)",
        "",
        "Each row is recipes/sft.py with the arguments shown, trained for every seed listed; the numbers are each "
        "run's final evaluation (its own log: adherence on the held-out frames' feasible intents per CFG weight, "
        f"the deployment decode's RFS with the classifier's intent at w = {DEPLOYMENT_WEIGHT:g}) and D1 of its final "
        "checkpoint (CFG "
        "off), mean ± std over seeds. Targets at the deployment weight: non-logged adherence ≥ "
        f"{100 * t['non_logged']:.0f}%, logged ≥ {100 * t['logged']:.0f}%, D1 ≥ {t['d1']:g} m, and at most "
        f"{t['rfs_loss']:g} held-out and full RFS below the default row (judged on the means: with one or two "
        "seeds a row's difference from the default is often inside the seed spread)."
        + (
            f" The *{adaptive}* columns decode each request under the intent-adaptive weight (the adherence "
            "section says how); the deployment decode, so RFS and D1, is the same under it, so its targets column "
            "judges the same RFS and D1 with those adherence values."
            if adaptive
            else ""
        ),
        "",
        markdown_table(head, rows),
        "",
    ]


def main_result_section(inp: ReportInputs) -> list[str]:
    rows = []
    if "multi" in inp.runs:
        pk = [peak(r) for r in inp.runs["multi"]]
        rows.append(
            [
                "SFT init",
                mean_spread([p["init"][HELD_OUT] for p in pk]),
                "--",
                mean_spread([p["init"]["eval/tr/held_out"] for p in pk], 1) + "%",
                mean_spread([p["init"]["eval/rfs/full"] for p in pk]),
            ]
        )
        rows.append(
            [
                "DIAL multi-intent, RL peak",
                mean_spread([p["peak"][HELD_OUT] for p in pk]),
                mean_spread([p["peak"][HELD_OUT] - p["init"][HELD_OUT] for p in pk]),
                mean_spread([p["peak"]["eval/tr/held_out"] for p in pk], 1) + "%",
                mean_spread([p["peak"]["eval/rfs/full"] for p in pk]),
            ]
        )
    return [
        "## Main result (DIAL Table 1 protocol)",
        "",
        markdown_table(["stage", "held RFS", "Δ RL", "TR (held)", "full RFS"], rows),
        "",
    ]


def strategies_section(inp: ReportInputs) -> list[str]:
    rows = []
    for name in inp.strategies:
        if name not in inp.runs:
            continue
        pk = [peak(r) for r in inp.runs[name]]
        c, s = inp.layouts[name]
        rows.append(
            [
                name,
                c,
                s,
                c * s,
                mean_spread([p["peak"][HELD_OUT] for p in pk]),
                "/".join(str(p["peak"]["step"]) for p in pk),
                mean_spread([p["peak"]["eval/tr/held_out"] for p in pk], 1) + "%",
                mean_spread([p["peak"]["eval/rfs/full"] for p in pk]),
                mean_spread([last_eval(rr)[HELD_OUT] for rr in inp.runs[name]]),
            ]
        )
    return [
        "## Multi- vs single-intent (DIAL Table 2)",
        "",
        "Mean ± std over seeds. *held peak* is the best of the run's held-out evaluations (the checkpoint "
        "selection rule), so it is optimistic by selection; *held at end* is the last iteration's.",
        "",
        markdown_table(
            ["group composition", "C", "S", "K", "held peak", "peak iter", "TR", "full RFS", "held at end"], rows
        ),
        "",
    ]


def reward_ablation_section(inp: ReportInputs) -> list[str]:
    """DIAL Table 4: multi-intent GRPO (seed 0) with only the training reward changed (runs ``reward-<row>``)."""
    main = inp.runs.get("multi", [None])[0]
    rewards = [n for n in inp.runs if n.startswith("reward-")]
    if not rewards or main is None:
        return []
    base = peak(main)["peak"][HELD_OUT]
    rows = []
    for name, rr in [("main (multi, seed 0)", main), *[(n, inp.runs[n][0]) for n in rewards]]:
        agg, tau, anchors = REWARD_VARIANTS["main" if name.startswith("main") else name[len("reward-") :]]
        pk = peak(rr)["peak"]
        rows.append(
            [
                name,
                agg,
                f"{tau:g}" if agg == "softmax" else "--",
                "dense" if len(anchors) > 2 else "standard (3, 5) s",
                f"{pk[HELD_OUT]:.3f}",
                f"{pk[HELD_OUT] - base:+.3f}",
                f"{pk['eval/tr/held_out']:.1f}%",
                f"{pk['eval/rfs/full']:.3f}",
                f"{last_eval(rr)[HELD_OUT]:.3f}",
            ]
        )
    header = ["reward", "rater aggregation", "τ", "trust-region anchors", "held peak", "Δ main", "TR", "full RFS"]
    return [
        "## Reward ablation (DIAL Table 4)",
        "",
        "Multi-intent GRPO, seed 0, only the training reward changed; every evaluation uses the standard "
        "RFS. Δ is against the main run with the same seed. One seed per row: read differences smaller "
        "than the seed spread of Table 2 as noise.",
        "",
        markdown_table([*header, "held at end"], rows),
        "",
    ]


def samples_per_intent_points(inp: ReportInputs) -> list[tuple[int, str, Rows]]:
    """(S, run name, rows) of the S sweep at C = 8 (runs ``S<n>``) with the main run (S = 2)."""
    main = inp.runs.get("multi", [None])[0]
    sweep = sorted((int(n[1:]), n) for n in inp.runs if n.startswith("S") and n[1:].isdigit())
    if not sweep or main is None:
        return []
    return sorted([(2, "multi", main), *[(s, n, inp.runs[n][0]) for s, n in sweep]])


def samples_per_intent_section(inp: ReportInputs) -> list[str]:
    """DIAL Figure 4 (the figure is written by :func:`write_figures`)."""
    pts = samples_per_intent_points(inp)
    if not pts:
        return []
    rows = [
        [
            s,
            8,
            8 * s,
            f"{peak(rr)['peak'][HELD_OUT]:.3f}",
            f"{last_eval(rr)[HELD_OUT]:.3f}",
            f"{peak(rr)['peak']['eval/tr/held_out']:.1f}%",
            f"{training_seconds(rr):.0f}",
        ]
        for s, n, rr in pts
    ]
    return [
        "## Samples per intent (DIAL Figure 4)",
        "",
        "Multi-intent GRPO with C = 8 intents and S samples each (K = 8·S trajectories per scene), seed 0; "
        "S = 2 is the main run. The group grows with S, so so does the cost of an iteration.",
        "",
        "![samples per intent](samples_per_intent.png)",
        "",
        markdown_table(["S", "C", "K", "held peak", "held at end", "TR at peak", "training s"], rows),
        "",
    ]


def claims_section(inp: ReportInputs) -> list[str]:
    """The paper's claims, each checked against this report's numbers (a finding, not a target)."""
    out = ceiling_claims(inp.per_scene, inp.logged_scenes, inp.ks) if inp.per_scene else []
    if "multi" in inp.runs:
        multi = [peak(r)["peak"][HELD_OUT] for r in inp.runs["multi"]]
        others = {
            name: [peak(r)["peak"][HELD_OUT] for r in inp.runs[name]]
            for name in inp.strategies
            if name not in ("multi", "none") and name in inp.runs
        }
        end = {
            name: mean_spread([last_eval(r)[HELD_OUT] for r in inp.runs[name]])
            for name in inp.strategies
            if name in inp.runs
        }
        if others:
            out.append(
                multi_intent_claim(multi, others, paired=inp.paired)
                + " At the last iteration: "
                + ", ".join(f"{k} {v}" for k, v in end.items())
                + "."
            )
        if "none" in inp.runs:
            none = [peak(r)["peak"][HELD_OUT] for r in inp.runs["none"]]
            out.append(intents_help_claim(multi, none, paired=inp.paired))
    return ["## The paper's claims, as measured here", "", *out, ""] if out else []


def ceiling_section(inp: ReportInputs) -> list[str]:
    if not inp.per_scene:
        return []
    bok = curve_means(inp.per_scene)
    return [
        "## Proposal ceiling: expected best-of-K standard RFS (DIAL Figure 3)",
        "",
        f"Unbiased order-statistic estimates from N = {inp.best_of_k_samples} ODE samples per held-out scene "
        f"(fresh noise each); the pooled curve draws K/8 per intent. Logged trajectory: {inp.logged:.3f}. The "
        "second plot is each curve's margin over the logged trajectory on the same scenes, with ±2 standard errors "
        "over scenes (also in `best_of_k.json`): where a band still covers 0 the crossing is not resolved.",
        "",
        "![best-of-K](best_of_k.png)",
        "",
        "![best-of-K margin](best_of_k_margin.png)",
        "",
        markdown_table(
            ["curve", *[f"K={k}" for k in inp.ks]],
            [
                [CURVE_LABELS.get(c, c), *[f"{v:.3f}" if v == v else "" for v in vals.values()]]
                for c, vals in bok.items()
            ],
        ),
        "",
    ]


def diversity_section(inp: ReportInputs) -> list[str]:
    rows = [
        [DIVERSITY_LABELS.get(name, name), *[mean_spread(d[k]) for k in ("D1", "D2", "D3@1", "D3@16", "gap")]]
        for name, d in inp.diversity.items()
    ]
    return [
        "## Diversity at a common iteration (DIAL Table 3)",
        "",
        "Every RL variant at its last iteration; D1 in metres; CFG off.",
        "",
        markdown_table(["sampling", "D1 (m)", "D2", "D3@1", "D3@16", "gap"], rows),
        "",
    ]


def curves_and_gallery_section(inp: ReportInputs) -> list[str]:
    return [
        "## Training curves (DIAL Figure 5)",
        "",
        "![curves](training_curves.png)",
        "",
        "![train vs held](train_vs_held.png)",
        "",
        "## Gallery",
        "",
        "Eight intent-conditioned trajectories (coloured, each with its standard RFS), raters and the logged "
        "future on held-out frames: SFT init, then the multi-intent RL peak.",
        "",
        "![gallery sft](gallery_sft.png)",
        "",
        "![gallery multi](gallery_multi_peak.png)",
        "",
    ]


def commands_and_time_section(inp: ReportInputs) -> list[str]:
    recorded = {f"sft-{k}": training_seconds(rows) for k, rows in inp.sft_rows.items()}
    recorded.update(inp.other_training_seconds)
    for name, jobs in inp.sft_ablation_jobs.items():
        for job, rows in zip(jobs, inp.sft_ablation.get(name, []), strict=True):
            recorded.setdefault(job, training_seconds(rows))
    for name, rows_list in inp.runs.items():
        seeds = inp.seeds if name in inp.strategies else (0,)
        recorded.update(
            {f"grpo-{name}-s{seed}": training_seconds(rows) for seed, rows in zip(seeds, rows_list, strict=True)}
        )
    recorded.update({k: v for k, v in inp.eval_seconds.items() if v > 0})  # 0: cached before times were recorded
    return [
        "## Commands",
        "",
        "```",
        *inp.commands,
        "```",
        "",
        "## Wall time (s, this machine)",
        "",
        "`this invocation`: what the driver spent on the job now (`reused`: it had finished before; "
        "`cached`: every evaluation was read from the cache; `workers`: computed by the evaluation worker processes, "
        "whose wall time together is the `eval-workers` row); `own time`: a training run's logged time, "
        "summed over resumed segments, or what an evaluation took when it ran (kept with the cache).",
        "",
        markdown_table(
            ["job", "this invocation", "own time"],
            [
                [
                    k,
                    v if isinstance(v, str) else f"{v:.0f}" if v else "reused",
                    f"{recorded[k]:.0f}" if k in recorded else "--",
                ]
                for k, v in inp.timings.items()
            ],
        ),
        "",
    ]


def closed_loop_report_section(inp: ReportInputs) -> list[str]:
    """Closed-loop driving in highway-env (:mod:`dial_trl.reproduce.closed_loop_report`)."""
    if not inp.closed_loop_rows:
        return []
    return closed_loop_section(
        inp.closed_loop_rows,
        inp.closed_loop_points,
        rfs_driving_correlations(inp.closed_loop_points),
        episodes_per_scenario=inp.closed_loop_episodes,
        videos=inp.closed_loop_videos,
    )


def premise_section(inp: ReportInputs) -> list[str]:
    if inp.premise is None:
        return []
    return [
        "## Premise, before any RL (DIAL §1, §4.2, Figures 1 and 3)",
        "",
        "Whether this benchmark has what DIAL's argument needs: raters that prefer another maneuver than the "
        "demonstrated one, ordinary sampling that stays below the logged trajectory, and intent-pooled sampling "
        "that reaches higher. Definitions: `dial_trl/reproduce/premise.py`.",
        "",
        *premise_markdown(inp.premise).splitlines(),
        "",
    ]


#: The report's sections, in order.
SECTIONS: tuple[Callable[[ReportInputs], list[str]], ...] = (
    header_section,
    premise_section,
    sft_section,
    adherence_section,
    sft_ablation_section,
    main_result_section,
    strategies_section,
    reward_ablation_section,
    samples_per_intent_section,
    claims_section,
    ceiling_section,
    diversity_section,
    closed_loop_report_section,
    curves_and_gallery_section,
    commands_and_time_section,
)


def render_report(inp: ReportInputs) -> str:
    return "\n".join(line for section in SECTIONS for line in section(inp))


def write_figures(inp: ReportInputs, out: Path) -> None:
    """The figures computed from run metrics alone: SFT loss, GRPO curves (held-out, and RL-train vs held-out)
    and the samples-per-intent sweep (the ceiling's figures come from
    :func:`dial_trl.reproduce.ceiling.write_ceiling_outputs`, the galleries from ``plot_gallery``)."""
    flow = {k: [r for r in rows if "losses/flow" in r] for k, rows in inp.sft_rows.items()}
    plot_curves(
        {f"SFT {k}": ([r["step"] for r in rows], [r["losses/flow"] for r in rows]) for k, rows in flow.items()},
        out / "sft_loss.png",
        "flow-matching loss",
        "Stage-1 training loss",
        xlabel="SFT step",
        logy=True,
    )
    curves_held, curves_split = {}, {}
    for name, rows_list in inp.runs.items():
        if name in inp.strategies:
            label = name if len(rows_list) == 1 else f"{name} (mean of {len(rows_list)} seeds)"
            curves_held[label] = seed_mean_curve(rows_list, HELD_OUT)
            curves_split[f"{name} held-out"] = curves_held[label]
            curves_split[f"{name} RL-train"] = seed_mean_curve(rows_list, "eval/rfs/rl_train")
    seeds = list(inp.seeds)
    seeds_txt = f"mean over seeds {seeds}" if len(seeds) > 1 else f"seed {seeds[0]}"
    plot_curves(curves_held, out / "training_curves.png", "held-out RFS", f"Held-out RFS during GRPO ({seeds_txt})")
    colours = {name: f"C{i}" for i, name in enumerate(inp.strategies)}
    plot_curves(
        curves_split,
        out / "train_vs_held.png",
        "RFS",
        f"RL-train split (dashed) vs held-out (solid), {seeds_txt}",
        styles={
            k: {"color": colours[k.rsplit(" ", 1)[0]], "ls": "--" if k.endswith("RL-train") else "-"}
            for k in curves_split
        },
    )
    pts = samples_per_intent_points(inp)
    if pts:
        plot_curves(
            {
                "held-out peak": ([p[0] for p in pts], [peak(p[2])["peak"][HELD_OUT] for p in pts]),
                "held-out at end": ([p[0] for p in pts], [last_eval(p[2])[HELD_OUT] for p in pts]),
            },
            out / "samples_per_intent.png",
            "held-out RFS",
            "Samples per intent (C = 8, K = 8·S)",
            xlabel="S (samples per intent)",
        )


def write_report(inp: ReportInputs, out: Path) -> Path:
    """Write the figures from run metrics and ``report.md`` into ``out``; returns the report's path."""
    out.mkdir(parents=True, exist_ok=True)
    write_figures(inp, out)
    if inp.closed_loop_points:
        plot_rfs_vs_driving(inp.closed_loop_points, out / "closed_loop_vs_rfs.png")
    (out / "report.md").write_text(render_report(inp))
    return out / "report.md"
