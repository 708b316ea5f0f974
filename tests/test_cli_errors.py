"""Every recipe and tool ends an expected failure with one line on stderr and exit status 2, leaves nothing behind,
and shows the traceback only with --debug or DIAL_DEBUG=1 (dial_trl/runtime/cli.py)."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.slow  # a fresh interpreter per case (~10 s each on 2 idle cores)

# {tmp}: the test's directory, holding one.pt (a 1-byte file), empty.pt, foreign/ (a folder of notes) and empty/
CASES = [
    (
        "recipes/grpo_multi_intent.py --preset smoke --init.sft_checkpoint {tmp}/one.pt --run.dir {tmp}/run",
        "one.pt is not a checkpoint",
    ),
    (
        "recipes/grpo_multi_intent.py --preset smoke --init.sft_checkpoint {tmp}/missing.pt --run.dir {tmp}/run",
        "missing.pt",
    ),
    ("recipes/sft.py --preset smoke --data.dataset {tmp}/foreign --run.dir {tmp}/run", "no benchmark at"),
    (
        "tools/write_submission.py --checkpoint {tmp}/one.pt --dataset {tmp}/foreign --out {tmp}/run.binproto "
        "--account_name a --method_name b",
        "one.pt is not a checkpoint",
    ),
    ("tools/adherence.py --checkpoints {tmp}/one.pt", "one.pt is not a checkpoint"),
    ("recipes/closed_loop.py --checkpoint {tmp}/one.pt", "one.pt"),
    ("tools/premise.py --intent {tmp}/one.pt --ordinary {tmp}/one.pt --cache {tmp}/run", "one.pt is not a checkpoint"),
    # memory a size option asks for: refused when the model is built, before the run directory holds anything
    ("recipes/sft.py --preset smoke --data.dataset {bench} --model.dim 1048576 --run.dir {tmp}/run", "out of memory"),
    # backbone weights that are not a state dict (1 byte, empty, text), found after the run directory was made:
    # its checkpoints/ folder was left behind
    *(
        (
            "recipes/sft.py --preset smoke --data.dataset {bench} --model.encoder.backend torchvision:resnet18 "
            f"--model.encoder.weights {{tmp}}/{name} --run.dir {{tmp}}/run",
            "not a state dict",
        )
        for name in ("one.pt", "empty.pt", "foreign/notes.txt")
    ),
    ("tools/compare_runs.py --variants a={tmp}/x b={tmp}/y --runs_root {tmp}/missing", "no such run"),
    ("tools/compare_runs.py --variants {tmp}/x", "give LABEL=VALUE"),
    ("recipes/sft.py --preset smoke --data.dataset null --run.dir {tmp}/run", "data.dataset"),
    # the SmolVLA policy's local directories: a missing one, or a hub id, is refused (nothing is downloaded)
    (
        "recipes/sft.py --preset smoke-vla --data.dataset {bench} --model.vla.vlm {tmp}/novlm "
        "--model.vla.build_tiny false --run.dir {tmp}/run",
        "novlm' is no local directory",
    ),
    (
        "recipes/sft.py --preset smoke-vla --data.dataset {bench} --model.vla.build_tiny false --run.dir {tmp}/run "
        "--model.vla.vlm HuggingFaceTB/SmolVLM2-500M-Video-Instruct",
        "is no local directory",
    ),
    # a W&B mode W&B does not know: refused before anything is written (W&B itself failed after the records)
    ("WANDB_MODE=weird recipes/sft.py --preset smoke --data.dataset {bench} --run.dir {tmp}/run", "WANDB_MODE='weird'"),
]


@pytest.fixture
def places(tmp_path):
    (tmp_path / "one.pt").write_bytes(b"x")
    (tmp_path / "empty.pt").write_bytes(b"")
    (tmp_path / "foreign").mkdir()
    (tmp_path / "foreign" / "notes.txt").write_text("mine")
    return tmp_path


def run(command: str, tmp: Path, bench: Path | None = None, **env: str) -> subprocess.CompletedProcess:
    """``command`` from the checkout, with ``NAME=value`` words before the script as its environment."""
    args = command.format(tmp=tmp, bench=bench).split()
    while "=" in args[0]:
        name, value = args.pop(0).split("=", 1)
        env[name] = value
    environ = {k: v for k, v in os.environ.items() if k != "DIAL_DEBUG"} | {"WANDB_MODE": "disabled", **env}
    return subprocess.run([sys.executable, *args], cwd=ROOT, env=environ, capture_output=True, text=True, timeout=300)


@pytest.mark.parametrize(
    "command,what",
    CASES,
    ids=[next(w for w in c.split() if "=" not in w).split("/")[-1] + f"-{i}" for i, (c, _) in enumerate(CASES)],
)
def test_an_expected_failure_is_one_line_exit_2_and_leaves_nothing(places, smoke_benchmark, command, what):
    before = sorted(p.relative_to(places) for p in places.rglob("*"))
    done = run(command, places, smoke_benchmark)
    lines = [line for line in done.stderr.splitlines() if line.strip()]
    assert done.returncode == 2, done.stderr[-2000:]
    assert "Traceback" not in done.stderr and len(lines) == 1 and what in lines[0], done.stderr[-2000:]
    assert sorted(p.relative_to(places) for p in places.rglob("*")) == before  # nothing written, nothing left


def test_the_traceback_is_behind_debug(places):
    command = "tools/adherence.py --checkpoints {tmp}/one.pt"
    assert "Traceback" in run(command + " --debug", places).stderr
    assert "Traceback" in run(command, places, DIAL_DEBUG="1").stderr
