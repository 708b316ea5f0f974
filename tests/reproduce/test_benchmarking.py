"""Benchmark records and the runner that tabulates them: the layout, the table, the README block,
and one real benchmark run end to end through ``tools/bench_all.py``."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from dial_trl.reproduce.benchmarking import BEGIN, END, make_record, read_record, replace_block, result, results_table

ROOT = Path(__file__).resolve().parents[2]


def _record(name: str, cpu: str, figures: list[tuple[str, float, str]]) -> dict:
    machine = {"cpu": cpu, "cpu_capability": "AVX2", "threads": 2, "torch": "2.11.0", "cuda": None}
    return {"benchmark": name, "machine": machine, "results": [result(*f) for f in figures]}


def test_a_figure_must_be_finite() -> None:
    assert result("x", 3, "s") == {"what": "x", "value": 3.0, "unit": "s"}
    for bad in (math.nan, math.inf):
        with pytest.raises(ValueError, match="not finite"):
            result("x", bad, "s")


def test_a_record_names_the_machine_it_ran_on() -> None:
    import torch

    rec = make_record("rfs", [result("a", 1.0, "x")], {"frames": 4})
    assert rec["benchmark"] == "rfs" and rec["args"] == {"frames": 4}
    assert rec["machine"]["torch"] == torch.__version__
    assert rec["machine"]["threads"] == torch.get_num_threads()


def test_table_of_records_on_one_machine() -> None:
    table = results_table(
        [
            _record("rfs", "EPYC", [("vectorised", 205123.4, "frames/s"), ("speed-up", 92.04, "x")]),
            _record("grpo", "EPYC", [("iteration", 0.0412, "s")]),
        ]
    )
    assert table.splitlines() == [
        "| benchmark | figure | value | unit |",
        "|---|---|---|---|",
        "| rfs | vectorised | 205,123 | frames/s |",
        "| rfs | speed-up | 92.04 | x |",
        "| grpo | iteration | 0.041 | s |",
        "",
        "Machine: EPYC (AVX2, 2 threads), torch 2.11.0.",
    ]


def test_table_of_records_from_two_machines_marks_each_row() -> None:
    lines = results_table(
        [_record("rfs", "EPYC", [("a", 1.5, "x")]), _record("actor", "Xeon", [("b", 250.0, "traj/s")])]
    ).splitlines()
    assert lines[0].endswith("| machine |")
    assert lines[2] == "| rfs | a | 1.50 | x | A |"
    assert lines[3] == "| actor | b | 250.0 | traj/s | B |"
    assert lines[-2:] == [
        "Machine A: EPYC (AVX2, 2 threads), torch 2.11.0.",
        "Machine B: Xeon (AVX2, 2 threads), torch 2.11.0.",
    ]


def test_replace_block_keeps_everything_outside_the_markers() -> None:
    text = f"intro\n{BEGIN}\nold table\n{END}\noutro\n"
    assert replace_block(text, "new\n") == f"intro\n{BEGIN}\nnew\n{END}\noutro\n"
    for broken in ("no markers", f"{END}\n{BEGIN}", f"{BEGIN}{END}{BEGIN}{END}"):
        with pytest.raises(ValueError):
            replace_block(broken, "x")


def test_read_record_refuses_what_is_not_a_record(tmp_path: Path) -> None:
    (tmp_path / "old.json").write_text(json.dumps({"bench": "threads", "rows": []}))
    with pytest.raises(ValueError, match="not a benchmark record"):
        read_record(tmp_path / "old.json")


@pytest.mark.slow
def bench_all_quick(name: str, out: Path, *extra: str) -> subprocess.CompletedProcess:
    """``tools/bench_all.py --quick --only NAME --out OUT EXTRA`` from the checkout; asserts it succeeded."""
    done = subprocess.run(
        [sys.executable, "tools/bench_all.py", "--quick", "--only", name, "--out", str(out), *extra],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    return done


def test_bench_all_runs_a_benchmark_and_rewrites_the_readme_block(tmp_path: Path) -> None:
    readme = tmp_path / "README.md"
    readme.write_text(f"# speed\n{BEGIN}\nstale\n{END}\n")
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "legacy.json").write_text("{}")  # ignored with a message, not fatal
    done = bench_all_quick("rfs", tmp_path / "out", "--readme", str(readme))
    rec = read_record(tmp_path / "out" / "rfs.json")
    figures = {r["what"].split(",")[0]: r["value"] for r in rec["results"]}
    # the ratio is the quotient of the two rates it was measured from
    assert figures["vectorised / loop"] == pytest.approx(
        figures["vectorised RFS"] / figures["per-frame NumPy loop (same data)"]
    )
    assert rec["details"]["max_abs_diff"] <= 1e-3
    text = readme.read_text()
    assert "stale" not in text and results_table([rec]) in text
    assert "ignoring" in done.stderr and "legacy.json" in done.stderr


def test_bench_actor_records_both_references_for_each_batch_size(tmp_path: Path) -> None:
    bench_all_quick("actor", tmp_path)
    figures = {r["what"]: r["value"] for r in read_record(tmp_path / "actor.json")["results"]}
    # the main shape (--scenes 2) under both kernels, and the extra one (--also_scenes 1) under the exact kernels
    for what in (
        "replay FLOP/s / its own matmuls' FLOP/s",
        "replay FLOP/s / its own matmuls' FLOP/s, fused kernels",
        "replay FLOP/s / its own matmuls' FLOP/s, 1 scenes",
        "replay FLOP/s / matmul FLOP/s, 1 scenes",
        "replay forward + backward, 1 x K = 8, 2 CPS steps",
    ):
        assert figures[what] > 0, what
    # one replay of 2 x 8 rollouts takes its time at its rate: traj/s = 16 / seconds, so the replay time of the
    # fused kernels over the exact ones is the inverse ratio of their rates
    assert figures["replay time, fused / exact kernels"] == pytest.approx(
        figures["replay forward + backward, 2 x K = 8, 2 CPS steps"]
        / figures["replay forward + backward, fused kernels"]
    )


def test_bench_encoders_records_each_backbone_against_the_small_cnn(tmp_path: Path) -> None:
    bench_all_quick("encoders", tmp_path)
    rec = read_record(tmp_path / "encoders.json")
    figures = {r["what"]: r["value"] for r in rec["results"]}
    rows = {r["name"]: r for r in rec["details"]}
    assert set(rows) == {"tiny_cnn", "resnet18-frozen-cached"}
    # each ratio is the quotient of the two step times it was measured from
    assert figures["resnet18-frozen-cached vs tiny_cnn"] == pytest.approx(
        figures["resnet18-frozen-cached s/step"] / figures["tiny_cnn s/step"]
    )
    assert figures["tiny_cnn vs tiny_cnn"] == pytest.approx(1.0)
    frozen = rows["resnet18-frozen-cached"]
    assert frozen["params_m"] > 11 and frozen["trainable_m"] < 0.1  # ResNet-18's 11.2 M frozen; projection trains
    assert frozen["tokens"] == [16, 128]  # grid 4 x 4 at the recipe's width


def test_bench_vla_records_the_tiny_vla_against_the_flow_policy(tmp_path: Path) -> None:
    pytest.importorskip("transformers")
    pytest.importorskip("num2words")
    bench_all_quick("vla", tmp_path)
    rec = read_record(tmp_path / "vla.json")
    figures = {r["what"]: r["value"] for r in rec["results"]}
    rows = {r["name"]: r for r in rec["details"]}
    assert set(rows) == {"flow", "tiny-vla"}  # --quick leaves the released size out
    for phase in ("sft", "grpo"):
        assert figures[f"tiny-vla {phase} vs flow"] == pytest.approx(
            figures[f"tiny-vla {phase} s/step"] / figures[f"flow {phase} s/step"]
        )
    # the tiny VLM's prefix: 4 image tokens + a two-word prompt + the state token; 64 hidden + 2 layers x K, V of
    # 2 heads x 16 + the mask channel
    assert rows["tiny-vla"]["prefix"] == [7, 64 + 2 * 2 * 32 + 1]
    assert rows["tiny-vla"]["trainable_m"] < rows["tiny-vla"]["params_m"]  # the VLM is frozen
