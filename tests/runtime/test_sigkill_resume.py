"""SIGKILL at random moments, then --run.resume: the weights end bit-identical to an uninterrupted run."""

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from dial_trl.runtime.checkpoint import load_checkpoint
from dial_trl.runtime.run_dir import LOCK_FILE

ROOT = Path(__file__).resolve().parents[2]


def kill_loop(cmd: list[str], run: Path, kills: int, rng: random.Random, max_delay: float) -> int:
    """Run ``cmd`` (``--resume`` appended once a checkpoint exists), SIGKILL it at a random moment after it has
    started (its line in machines.jsonl is written once its setup is validated), ``kills`` times, then let it
    finish. Returns the number of kills that landed before the process ended by itself."""
    landed = 0
    machines = run / "machines.jsonl"
    for attempt in range(kills + 1):
        resume = ["--run.resume", "true"] if (run / "checkpoints" / "last.pt").exists() else []
        started = len(machines.read_text().splitlines()) if machines.exists() else 0
        proc = subprocess.Popen(
            cmd + resume, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True
        )
        if attempt == kills:
            _, err = proc.communicate(timeout=600)
            assert proc.returncode == 0, err.decode()[-3000:]
            break
        deadline = time.time() + 180
        while (
            proc.poll() is None
            and time.time() < deadline
            and (not machines.exists() or len(machines.read_text().splitlines()) == started)
        ):
            time.sleep(0.05)
        time.sleep(rng.uniform(0.05, max_delay))
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            landed += 1
        proc.wait()
    return landed


def weights(path: Path) -> dict:
    return load_checkpoint(path)["model"]


@pytest.mark.slow
def test_sigkill_at_random_moments_then_resume_gives_bit_identical_weights(tmp_path, smoke_benchmark, load_recipe):
    rng = random.Random(14)
    base = [
        sys.executable,
        "recipes/sft.py",
        "--preset",
        "smoke",
        "--data.dataset",
        str(smoke_benchmark),
        "--run.wandb",
        "false",
        "--optim.steps",
        "24",
        "--run.checkpoint_every",
        "4",
        "--eval.every",
        "12",
        "--run.threads",
        "1",
    ]
    ref = tmp_path / "sft-ref"
    subprocess.run(base + ["--run.dir", str(ref)], cwd=ROOT, check=True, capture_output=True)
    killed = tmp_path / "sft-killed"
    assert kill_loop(base + ["--run.dir", str(killed)], killed, 2, rng, 1.5) >= 1
    a, b = weights(ref / "checkpoints" / "last.pt"), weights(killed / "checkpoints" / "last.pt")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert not list(killed.rglob(".*.tmp-*")) and not (killed / LOCK_FILE).exists()
    steps = [r["step"] for r in map(json.loads, (killed / "metrics.jsonl").read_text().splitlines())]
    assert steps == [r["step"] for r in map(json.loads, (ref / "metrics.jsonl").read_text().splitlines())]

    grpo = [
        sys.executable,
        "recipes/grpo_multi_intent.py",
        "--preset",
        "smoke",
        "--init.sft_checkpoint",
        str(ref / "checkpoints" / "last.pt"),
        "--run.wandb",
        "false",
        "--optim.iterations",
        "8",
        "--run.checkpoint_every",
        "1",
        "--eval.every",
        "4",
        "--run.threads",
        "1",
    ]
    gref = tmp_path / "grpo-ref"
    subprocess.run(grpo + ["--run.dir", str(gref)], cwd=ROOT, check=True, capture_output=True)
    gkilled = tmp_path / "grpo-killed"
    assert kill_loop(grpo + ["--run.dir", str(gkilled)], gkilled, 1, rng, 0.8) >= 1
    a, b = weights(gref / "checkpoints" / "last.pt"), weights(gkilled / "checkpoints" / "last.pt")
    assert all(torch.equal(a[k], b[k]) for k in a)
    steps = [r["step"] for r in map(json.loads, (gkilled / "metrics.jsonl").read_text().splitlines())]
    assert steps == [r["step"] for r in map(json.loads, (gref / "metrics.jsonl").read_text().splitlines())]

    # a GRPO checkpoint given as the SFT one is refused in one line (it used to suggest building over '.')
    grpo_recipe = load_recipe("grpo_multi_intent")
    with pytest.raises(SystemExit) as err:
        grpo_recipe.main(
            [
                "--preset",
                "smoke",
                "--init.sft_checkpoint",
                str(gref / "checkpoints" / "last.pt"),
                "--run.dir",
                str(tmp_path / "wrong"),
                "--run.wandb",
                "false",
            ]
        )
    assert "not an SFT one" in str(err.value.code) and "--out ." not in str(err.value.code)
