"""The decisive experiment's report from records alone (dial_trl/reproduce/experiment_report.py)."""

import math

import pytest

from dial_trl.reproduce.experiment_report import (
    FINDINGS_BEGIN,
    FINDINGS_END,
    margin_table,
    verdict,
    write_experiment_report,
)
from dial_trl.reproduce.records import make_record, write_record

SCENES = 4


def _rec(name, kind, last, *, parent=None, decodes, **extra):
    rows = [{"step": 0, "eval/rfs/held_out": 6.0, "eval/rfs/rl_train": 6.0, "eval/rfs/test": 6.0}]
    rows += [{"step": 1, "train/reward": 0.1, "train/kl_to_ref": 0.0, "train/clip_fraction": 0.0}]
    rows += [{"step": 1, "eval/rfs/held_out": 6.5, "eval/rfs/rl_train": 6.5, "eval/rfs/test": 6.5}]
    return make_record(
        name=name,
        kind=kind,
        command=[],
        config={},
        commit="c0ffee0",
        data_hash="d",
        machine={"segments": [{"cpu": "cpu", "cpu_capability": "AVX2", "threads": 1}]},
        checkpoints={"last": last},
        rows=rows,
        eval_names=("rfs/rl_train", "rfs/held_out", "rfs/test"),
        parent=parent,
        decodes=decodes,
        extra=extra,
    )


def _all(x):
    return {d: [x] * SCENES for d in ("classifier", "classifier_w1", "null", "oracle", "refit")} | {
        "accuracy/classifier": [0.5] * SCENES,
        "accuracy/refit": [1.0] * SCENES,
    }


def _three_seeds(tmp_path):
    """Three seeds: multi gains 0.3, 0.4, 0.5 over its start and beats random by 0.1, 0.2, 0.3 (scene by scene,
    no scene spread), so the t intervals are by hand: mean ± t(0.975, 2) · sd / sqrt(3), sd 0.1."""
    records = tmp_path / "records"
    for seed in range(3):
        sft = f"{seed}" * 64
        write_record(
            records,
            _rec(f"sft-intent-s{seed}", "sft", sft, decodes={"last": {"test": _all(6.0)}}, model="intent", seed=seed),
        )
        for arm, gain in (("multi", 0.3 + 0.1 * seed), ("random", 0.2)):
            dec = {"test": _all(6.0 + gain)}
            write_record(
                records,
                _rec(
                    f"{arm}-s{seed}",
                    "grpo",
                    f"{arm[0]}{seed}" * 32,
                    parent={"name": f"sft-intent-s{seed}", "sha256": sft},
                    decodes={"selected": dec, "last": dec},
                    stage="compare",
                    arm=arm,
                    seed=seed,
                    selected_iteration=1,
                ),
            )


def test_the_report_reads_each_margin_from_the_records(tmp_path):
    _three_seeds(tmp_path)
    text = write_experiment_report(tmp_path).read_text()
    half = 4.302653 * 0.1 / math.sqrt(3)
    assert f"GRPO improves `multi`'s deployed policy: +0.400 [t: {0.4 - half:+.3f}, {0.4 + half:+.3f}]" in text
    assert f"(DIAL Table 2): +0.200 [t: {0.2 - half:+.3f}, {0.2 + half:+.3f}]" in text
    # three seeds: t(2) is wide (0.2 ± 0.248), so the Table 2 margin is level, and the paper's 0.22 is inside it
    assert text.split("DIAL Table 2")[1].splitlines()[0].endswith("level; does not exclude the paper's +0.220")
    assert "GRPO improves `multi`'s deployed policy" in text and "— holds" in text
    assert (tmp_path / "comparison_curves.png").stat().st_size > 0
    assert "| intent SFT (start) | 3 | 6.000 |" in text


def test_verdicts_read_both_intervals():
    t, boot = margin_table({0: ([0.0, 0.0], [1.0, 1.2]), 1: ([0.0, 0.0], [1.1, 0.9]), 2: ([0.0] * 2, [1.0] * 2)})
    assert t["mean"] == pytest.approx((1.1 + 1.0 + 1.0) / 3) and verdict(t, boot) == "holds"
    level = {"low": -0.1, "high": 0.15, "mean": 0.02}
    assert verdict(level, level, 0.22) == "level; excludes the paper's +0.220"
    assert verdict(level, {"low": -0.1, "high": 0.3}, 0.22) == "level; does not exclude the paper's +0.220"
    assert verdict({"low": -0.5, "high": -0.1}, {"low": -0.4, "high": -0.05}) == "reversed"
    assert verdict({"low": math.nan, "high": math.nan}, {"low": 0.1, "high": 0.2}).startswith("nominal")


def test_the_findings_block_is_rewritten_from_the_records_and_nothing_else(tmp_path):
    """The text between the markers is the records' figures (by hand as above: multi +0.400, multi − random
    +0.200, both ± 4.302653 · 0.1 / sqrt(3)); the authors' prose around it stays byte for byte; a file without the
    markers is not touched."""
    _three_seeds(tmp_path)
    prose_before, prose_after = "# Findings\n\nOur words, kept.\n\n", "\n\n## Doubts\n\n- ours too\n"
    findings = tmp_path / "findings.md"
    findings.write_text(f"{prose_before}{FINDINGS_BEGIN}\n- stale figure +9.999\n{FINDINGS_END}{prose_after}")
    write_experiment_report(tmp_path)
    text = findings.read_text()
    assert text.startswith(prose_before + FINDINGS_BEGIN) and text.endswith(FINDINGS_END + prose_after)
    assert "+9.999" not in text
    half = 4.302653 * 0.1 / math.sqrt(3)
    assert f"`multi` +0.400 (t [{0.4 - half:+.3f}, {0.4 + half:+.3f}]" in text
    table2 = text.split("(DIAL Table 2; the paper's +0.22)**: ")[1].splitlines()[0]
    assert table2.startswith(f"+0.200 (t [{0.2 - half:+.3f}, {0.2 + half:+.3f}]")
    assert table2.endswith("the paper's +0.22 lies inside the t interval.")
    # no scene spread and no seed spread of the oracle decode: the conditional policy moved by exactly the gain
    assert "`random` +0.200 (t [+0.200, +0.200]" in text.split("Did GRPO move the conditional policy?")[1]
    rerun = findings.read_text()
    write_experiment_report(tmp_path)
    assert findings.read_text() == rerun  # idempotent
    findings.write_text("no markers here\n")
    write_experiment_report(tmp_path)
    assert findings.read_text() == "no markers here\n"
