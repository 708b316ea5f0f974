"""Multi-process training under torchrun (issue #18): exactness against one process, and clear refusals."""

import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]


def _run(cmd, **kw):
    done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=1200, **kw)
    assert done.returncode == 0, done.stderr[-3000:]
    return done


def _torchrun(n, script, args):
    return [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={n}", script, *args]


def _weights(run_dir):
    from dial_trl.checkpoint import load_checkpoint

    return load_checkpoint(Path(run_dir) / "checkpoints" / "last.pt")["model"]


def test_sft_two_processes_give_the_one_process_weights(tmp_path, smoke_benchmark):
    """Same global batch (16): 2 gloo processes x 8 frames = 1 process x 16, within float round-off (the
    all-reduce adds the two halves' gradients in another order; Adam's normalisation amplifies the round-off of
    near-zero gradient components a little at every step)."""
    common = [
        "--preset",
        "smoke",
        "--data.dataset",
        str(smoke_benchmark),
        "--optim.steps",
        "4",
        "--run.checkpoint_every",
        "2",
        "--run.threads",
        "1",
        "--run.wandb",
        "false",
        "--run.device",
        "cpu",
        "--run.collective_timeout_s",
        "300",  # a rank left alone by a failure gives up within the test's time
    ]
    _run([sys.executable, "recipes/sft.py", *common, "--run.dir", str(tmp_path / "one")])
    _run(_torchrun(2, "recipes/sft.py", [*common, "--run.dir", str(tmp_path / "two")]))
    one, two = _weights(tmp_path / "one"), _weights(tmp_path / "two")
    assert one.keys() == two.keys()
    diff = max((one[k].float() - two[k].float()).abs().max().item() for k in one if one[k].is_floating_point())
    assert diff <= 1e-5, diff
    # rank 0 alone wrote the run directory: one metrics file, one config, one machine record per segment
    assert len((tmp_path / "two" / "machines.jsonl").read_text().splitlines()) == 1


def test_global_batch_must_divide_over_the_processes(tmp_path, smoke_benchmark):
    args = ["--preset", "smoke", "--data.dataset", str(smoke_benchmark), "--optim.batch_size", "15"]
    done = subprocess.run(
        _torchrun(2, "recipes/sft.py", [*args, "--run.dir", str(tmp_path / "r"), "--run.threads", "1"]),
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode != 0 and "not divisible by the 2 processes" in done.stderr


def test_device_cuda_without_a_gpu_is_refused():
    from dial_trl.distributed import resolve_device

    if torch.cuda.is_available():
        pytest.skip("a GPU is visible")
    with pytest.raises(RuntimeError, match="no CUDA device"):
        resolve_device("cuda")
    assert resolve_device("auto").type == "cpu"
