"""The SFT recipe end to end: runs, resumes, stops and refuses as documented."""

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from dial_trl.objectives.flow_matching import FlowMatchingLoss
from dial_trl.runtime.checkpoint import CheckpointError, load_checkpoint
from dial_trl.runtime.metric_log import read_metrics
from dial_trl.runtime.policy_io import policy_from_checkpoint

ROOT = Path(__file__).resolve().parents[2]
TINY = [
    "--model.dim",
    "32",
    "--model.encoder_depth",
    "1",
    "--model.head_depth",
    "1",
    "--model.heads",
    "2",
    "--optim.batch_size",
    "8",
    "--eval.num_steps",
    "2",
    "--optim.warmup_steps",
    "2",
    "--run.wandb",
    "false",
]
#: no evaluation until the end of a short run, and none of the adherence decodes then
NO_EVAL = ["--eval.every", "1000", "--eval.adherence_weights", "[]", "--eval.adherence_slopes", "[]"]


def smoke_sft_argv(dataset, run, *extra: str) -> list[str]:
    """Arguments of a smoke SFT run on ``dataset`` into ``run`` with W&B off, then ``extra``."""
    return ["--preset", "smoke", "--data.dataset", str(dataset), "--run.dir", str(run), "--run.wandb", "false", *extra]


# ---------------------------------------------------------------- the recipe
@pytest.mark.slow
def test_smoke_recipe_runs_end_to_end_as_a_subprocess(tmp_path, smoke_benchmark):
    run = tmp_path / "run"
    env = {**os.environ, "WANDB_MODE": "offline"}
    done = subprocess.run(
        [
            sys.executable,
            "recipes/sft.py",
            "--preset",
            "smoke",
            "--data.dataset",
            str(smoke_benchmark),
            "--run.dir",
            str(run),
        ],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    assert f"final checkpoint: {(run / 'checkpoints' / 'last.pt').resolve()}" in done.stdout
    rows = read_metrics(run)
    flows = [r["losses/flow"] for r in rows if "losses/flow" in r]
    assert len(flows) == 4 and flows[-1] < flows[0]  # the loss decreases
    evals = [r for r in rows if "eval/rfs/full" in r]
    assert len(evals) == 2 and 0.0 <= evals[-1]["eval/rfs/full"] <= 10.0
    assert list((run / "wandb").glob("offline-run-*"))
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["optim"]["steps"] == 40 and cfg["loss"]["p_drop"] == 0.1 and cfg["preset"] == "smoke"
    policy, payload = policy_from_checkpoint(run / "checkpoints" / "last.pt")
    assert payload["step"] == 40 and policy.normalizer.action_std.shape == (20, 2)
    # a second run into the same directory is refused, not overwritten
    again = subprocess.run(
        [
            sys.executable,
            "recipes/sft.py",
            "--preset",
            "smoke",
            "--data.dataset",
            str(smoke_benchmark),
            "--run.dir",
            str(run),
        ],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert again.returncode != 0 and "--run.resume true" in again.stderr


def test_resume_is_exact(tmp_path, smoke_benchmark, load_recipe):
    """6 steps in one go == 3 steps, Ctrl-C, --resume, 3 more steps: same losses, same weights."""
    sft = load_recipe("sft")
    common = [
        "--data.dataset",
        str(smoke_benchmark),
        *TINY,
        "--eval.every",
        "1000",
        "--run.log_every",
        "1",
        "--optim.steps",
        "6",
    ]
    full = sft.main([*common, "--run.dir", str(tmp_path / "full"), "--run.checkpoint_every", "6"])
    split = tmp_path / "split"
    argv = [*common, "--run.dir", str(split), "--run.checkpoint_every", "100"]
    _interrupt_after(sft, argv, stop_at=3)
    assert load_checkpoint(split / "checkpoints" / "last.pt")["step"] == 3
    sft.main([*argv, "--run.resume", "true"])
    a = load_checkpoint(full)["model"]
    b = load_checkpoint(split / "checkpoints" / "last.pt")["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    la = [r["losses/flow"] for r in read_metrics(tmp_path / "full") if "losses/flow" in r]
    lb = [r["losses/flow"] for r in read_metrics(split) if "losses/flow" in r]
    assert la == lb and len(la) == 6
    # Each segment records the machine it ran on (results are bit-exact per machine, not across CPU ISAs).
    segments = [json.loads(line) for line in (split / "machines.jsonl").read_text().splitlines()]
    assert [s["resume"] for s in segments] == [False, True]
    assert all(
        s["cpu_capability"] == torch.backends.cpu.get_cpu_capability()
        and s["threads"] == sft.SFTConfig().run.threads  # the default: OMP_NUM_THREADS or 2
        and s["torch"] == torch.__version__
        for s in segments
    )


def _interrupt_after(sft, argv, stop_at):
    """Run the recipe in-process and deliver SIGINT after ``stop_at`` optimizer steps."""
    real_step = torch.optim.AdamW.step
    count = {"n": 0}

    def step(self, *a, **k):
        out = real_step(self, *a, **k)
        count["n"] += 1
        if count["n"] == stop_at:
            os.kill(os.getpid(), signal.SIGINT)
        return out

    torch.optim.AdamW.step = step
    old = signal.getsignal(signal.SIGINT)
    try:
        with pytest.raises(SystemExit) as exc:
            sft.main(argv)
        assert exc.value.code == 130
    finally:
        torch.optim.AdamW.step = real_step
        signal.signal(signal.SIGINT, old)


def test_non_finite_loss_stops_naming_the_step_and_keeps_last_good_checkpoint(
    tmp_path, smoke_benchmark, monkeypatch, load_recipe
):
    sft = load_recipe("sft")
    real = FlowMatchingLoss.forward
    calls = {"n": 0}

    def poisoned(self, td):
        out = real(self, td)
        calls["n"] += 1
        if calls["n"] == 5:
            out["loss_flow"] = out["loss_flow"] * float("nan")
        return out

    monkeypatch.setattr(FlowMatchingLoss, "forward", poisoned)
    run = tmp_path / "nan"
    old = signal.getsignal(signal.SIGINT)
    with pytest.raises(SystemExit) as exc:
        sft.main(
            [
                "--data.dataset",
                str(smoke_benchmark),
                *TINY,
                "--run.dir",
                str(run),
                "--optim.steps",
                "10",
                "--run.checkpoint_every",
                "2",
                "--eval.every",
                "1000",
            ]
        )
    signal.signal(signal.SIGINT, old)
    assert "non-finite loss at step 5" in str(exc.value.code)
    assert load_checkpoint(run / "checkpoints" / "last.pt")["step"] == 4


def test_missing_dataset_and_corrupt_checkpoint_are_clear_errors(tmp_path, load_recipe):
    sft = load_recipe("sft")
    from dial_trl.data import DatasetError, load_benchmark

    bad = tmp_path / "not_a_dataset"
    bad.mkdir()
    with pytest.raises(SystemExit) as exc:  # one line naming the problem and the fix, no traceback
        sft.main(["--data.dataset", str(bad), *TINY, "--run.dir", str(tmp_path / "r")])
    assert "build_dataset.py" in str(exc.value.code) and str(bad) in str(exc.value.code)
    with pytest.raises(DatasetError, match="build_dataset.py"):
        load_benchmark(bad)
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError):
        load_checkpoint(junk)


def test_checkpoints_load_with_weights_only(tmp_path, smoke_benchmark, load_recipe):
    sft = load_recipe("sft")
    old = signal.getsignal(signal.SIGINT)
    path = sft.main(
        [
            "--data.dataset",
            str(smoke_benchmark),
            *TINY,
            "--run.dir",
            str(tmp_path / "w"),
            "--optim.steps",
            "2",
            "--eval.every",
            "1000",
        ]
    )
    signal.signal(signal.SIGINT, old)
    payload = torch.load(path, weights_only=True)
    assert {"model", "optimizer", "scheduler", "rng", "config", "step", "model_config"} <= set(payload)


def test_fused_kernels_are_recorded_train_to_rounding_of_exact_and_cannot_be_mixed_on_resume(
    tmp_path, smoke_benchmark, load_recipe
):
    """--kernels fused on the adaLN head: the run's config says so, its losses agree with the exact kernels' within
    float rounding (the first bit for bit: adaLN-Zero blocks start as the identity, so the attention's layout cannot
    reach the output), and resuming it under other kernels is refused. Whether later steps differ in their last
    bits depends on the CPU's kernels, so nothing here asks them to."""
    sft = load_recipe("sft")
    common = [
        "--data.dataset",
        str(smoke_benchmark),
        *TINY,
        "--model.conditioning",
        "adaln",
        *NO_EVAL,
        "--run.log_every",
        "1",
        "--optim.warmup_steps",
        "1",
        "--optim.steps",
        "4",
    ]
    losses = {}
    for kernels in ("exact", "fused"):
        run_dir = tmp_path / kernels
        sft.main([*common, "--kernels", kernels, "--run.dir", str(run_dir)])
        assert json.loads((run_dir / "config.json").read_text())["kernels"] == kernels
        losses[kernels] = [r["losses/flow"] for r in read_metrics(run_dir) if "losses/flow" in r]
    assert len(losses["exact"]) == len(losses["fused"]) == 4
    assert losses["exact"][0] == losses["fused"][0]
    assert losses["fused"] == pytest.approx(losses["exact"], rel=1e-5)
    with pytest.raises(SystemExit):
        sft.main([*common, "--kernels", "exact", "--run.dir", str(tmp_path / "fused"), "--run.resume", "true"])


def test_resuming_a_checkpoint_from_before_a_field_existed_continues_the_training_it_began(
    tmp_path, smoke_benchmark, load_recipe
):
    """A checkpoint whose config predates ``loss.classifier_trains_encoder`` and ``loss.p_scene_drop`` trained the
    joint classifier without scene dropout. Resuming it under today's defaults (detached, 0.1) would switch the
    loss half way through a run, so it is refused naming both fields; asking for the old settings resumes it."""
    from dial_trl.runtime.checkpoint import save_checkpoint

    sft = load_recipe("sft")
    coupled = ["--loss.classifier_trains_encoder", "true", "--loss.p_scene_drop", "0"]
    common = [
        "--data.dataset",
        str(smoke_benchmark),
        *TINY,
        *NO_EVAL,
        "--run.dir",
        str(tmp_path / "run"),
    ]
    sft.main([*common, *coupled, "--optim.steps", "2"])
    last = tmp_path / "run" / "checkpoints" / "last.pt"
    payload = load_checkpoint(last)
    del payload["config"]["loss"]["classifier_trains_encoder"], payload["config"]["loss"]["p_scene_drop"]
    save_checkpoint(last, payload)
    resume = [*common, "--optim.steps", "3", "--run.resume", "true", "--run.resume_override", "optim.steps"]
    with pytest.raises(SystemExit) as err:
        sft.main(resume)
    assert "loss.classifier_trains_encoder: True (checkpoint) -> False (now)" in str(err.value.code)
    assert "loss.p_scene_drop: 0.0 (checkpoint) -> 0.1 (now)" in str(err.value.code)
    sft.main([*resume, *coupled])
    assert load_checkpoint(last)["step"] == 3
