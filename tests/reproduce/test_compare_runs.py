"""tools/compare_runs.py: runs of reports that differ in one setting, paired by seed (figures by hand)."""

import json
import math
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def write_run(path: Path, held: list[float], full: list[float], update_s: float) -> None:
    path.mkdir(parents=True)
    rows = [
        {"step": 20 * i, "eval/rfs/held_out": h, "eval/rfs/full": f}
        for i, (h, f) in enumerate(zip(held, full, strict=True))
    ]
    rows += [{"step": i, "time/collect_s": 1.0, "time/update_s": update_s} for i in range(1, 4)]
    (path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))


def test_paired_margins_and_table_three_d1(tmp_path):
    runs = tmp_path / "runs"
    # baseline peaks 8.0, 8.2, 8.4 at evaluation 1; the variant's 8.1, 8.4, 8.4 -> per-seed margins .1, .2, 0
    for seed, (a, b) in enumerate([(8.0, 8.1), (8.2, 8.4), (8.4, 8.4)]):
        write_run(runs / "grpo" / f"base-multi-s{seed}", [7.0, a, 7.5], [6.0, 6.5, 6.0], 3.0)
        write_run(runs / "grpo" / f"w2-multi-s{seed}", [7.0, b, 7.0], [6.0, 7.0, 6.0], 1.0)
    for name, d1 in (("base", "8.000 ± 0.500"), ("w2", "9.000 ± 0.100")):
        (tmp_path / name).mkdir()
        (tmp_path / name / "report.md").write_text(
            "## Intent adherence\n\n| multi | 41.5 ± 1.0 | 70.9 ± 3.8 |\n\n"  # another table's row: not D1
            f"## Diversity at a common iteration (DIAL Table 3)\n\n| multi | {d1} | 1.5 ± 0.1 |\n\n## Training\n"
        )
    out = subprocess.run(
        [sys.executable, "tools/compare_runs.py", "--variants", f"base={tmp_path / 'base'}", f"w2={tmp_path / 'w2'}"]
        + ["--strategies", "multi", "--runs_root", str(runs)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    se = math.sqrt(((0.1 - 0.1) ** 2 + (0.2 - 0.1) ** 2 + (0.0 - 0.1) ** 2) / 2) / math.sqrt(3)  # 0.0577
    assert f"| held peak, margin over base | -- | +0.100 ± {se:.3f} |" in out  # 0.1 < 2 SE: no star
    assert "| full RFS at peak, margin over base | -- | +0.500 ± 0.000 * |" in out
    assert "| held peak | 8.200 ± 0.163 | 8.300 ± 0.141 |" in out  # population std, as the reports print it
    assert "| update s/it | 3.000 ± 0.000 | 1.000 ± 0.000 |" in out
    assert "| D1 at end (m) | 8.000 ± 0.500 | 9.000 ± 0.100 |" in out


def test_runs_of_two_datasets_are_not_paired_and_bad_input_is_one_line(tmp_path):
    """Runs of two different datasets gave a table of margins (starred); a malformed variant and a missing run
    ended in tracebacks. Each is now one line, exit 2."""
    from dial_trl.runtime.checkpoint import save_checkpoint

    runs = tmp_path / "runs"
    for name, data in (("a-multi-s0", "1111111111111111"), ("b-multi-s0", "2222222222222222")):
        write_run(runs / "grpo" / name, [7.0, 8.0], [6.0, 6.5], 1.0)
        save_checkpoint(runs / "grpo" / name / "checkpoints" / "last.pt", {"kind": "grpo", "dataset_hash": data})
    base = [sys.executable, "tools/compare_runs.py", "--strategies", "multi", "--seeds", "0", "--runs_root", str(runs)]
    for extra, what in (
        (["--variants", f"a={tmp_path / 'a'}", f"b={tmp_path / 'b'}"], "trained on different data"),
        (["--variants", "a"], "give LABEL=VALUE"),
        (["--variants", f"a={tmp_path / 'a'}", f"c={tmp_path / 'c'}"], "no such run"),
    ):
        done = subprocess.run([*base, *extra], cwd=ROOT, capture_output=True, text=True)
        lines = [line for line in done.stderr.splitlines() if line.strip()]
        assert done.returncode == 2 and "Traceback" not in done.stderr, done.stderr[-800:]
        assert what in lines[-1], done.stderr[-800:]
