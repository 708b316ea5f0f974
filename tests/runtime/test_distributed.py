"""Multi-process training under torchrun: exactness against one process, and clear refusals."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[2]


def _run(cmd, **kw):
    done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=1200, **kw)
    assert done.returncode == 0, done.stderr[-3000:]
    return done


def _torchrun(n, script, args):
    return [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={n}", script, *args]


def _weights(run_dir):
    from dial_trl.runtime.checkpoint import load_checkpoint

    return load_checkpoint(Path(run_dir) / "checkpoints" / "last.pt")["model"]


@pytest.mark.slow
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
    # the sharded evaluation (each rank decodes its share of the pool) gives the one-process metrics
    got, ref = _metrics_by_step(tmp_path / "two"), _metrics_by_step(tmp_path / "one")
    evals = [k for k in ref[4] if k.startswith("eval/") and ref[4][k] == ref[4][k]]  # (NaN: an absent intent)
    assert "eval/rfs/full" in evals and "eval/adherence/w1.5/overall" in evals
    assert "eval/adherence-a0.75/w1.5/overall" in evals  # the intent-adaptive weight's, sharded the same way
    for k in evals:
        assert got[4][k] == pytest.approx(ref[4][k], rel=1e-4, abs=1e-6), k


def _refused_by_two_processes(script, args, run_dir):
    """``script`` under a 2-process torchrun exits non-zero; its stderr."""
    done = subprocess.run(
        _torchrun(2, script, [*args, "--run.dir", str(run_dir), "--run.threads", "1"]),
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode != 0
    return done.stderr


@pytest.mark.slow
def test_global_batch_must_divide_over_the_processes(tmp_path, smoke_benchmark):
    args = ["--preset", "smoke", "--data.dataset", str(smoke_benchmark), "--optim.batch_size", "15"]
    assert "not divisible by the 2 processes" in _refused_by_two_processes("recipes/sft.py", args, tmp_path / "r")


def test_device_cuda_without_a_gpu_is_refused():
    from dial_trl.runtime.distributed import resolve_device

    if torch.cuda.is_available():
        pytest.skip("a GPU is visible")
    with pytest.raises(RuntimeError, match="no CUDA device"):
        resolve_device("cuda")
    assert resolve_device("auto").type == "cpu"


def _max_diff(a, b):
    return max((a[k].float() - b[k].float()).abs().max().item() for k in a if a[k].is_floating_point())


def _split_key_biases(state):
    """(every tensor with the key third of each attention ``in_proj_bias`` cut out, those key thirds). A key
    bias's gradient is zero in exact arithmetic (a softmax does not change when one constant is added to all the
    logits of a row), so it receives round-off, which Adam, normalising by its size, turns into steps of up to
    one learning rate either way — under any change of summation order, not only a second process."""
    rest, key = dict(state), {}
    for k, v in state.items():
        if k.endswith("in_proj_bias"):
            e = v.numel() // 3
            rest[k], key[k] = torch.cat([v[:e], v[2 * e :]]), v[e : 2 * e]
    return rest, key


def _metrics_by_step(run_dir):
    out = {}
    for line in (Path(run_dir) / "metrics.jsonl").read_text().splitlines():
        row = json.loads(line)
        out.setdefault(row["step"], {}).update(row)
    return out


def test_noise_shards_are_rows_of_the_global_draw():
    from dial_trl.policy.samplers import NoiseShard, standard_normal

    full = torch.randn((6, 20, 2), generator=torch.Generator().manual_seed(3))
    parts = [
        standard_normal((3, 20, 2), generator=torch.Generator().manual_seed(3), device="cpu", shard=NoiseShard(6, r))
        for r in (slice(0, 3), slice(3, 6))
    ]
    assert torch.equal(torch.cat(parts), full)
    alone = standard_normal((6, 20, 2), generator=torch.Generator().manual_seed(3), device="cpu")
    assert torch.equal(alone, full)  # one process: the plain draw
    with pytest.raises(ValueError, match="do not match"):
        standard_normal((2, 20, 2), generator=None, device="cpu", shard=NoiseShard(6, slice(0, 3)))


def test_env_ranks_hold_the_single_process_groups():
    from dial_trl import keys
    from dial_trl.envs.scene_bandit import SceneBanditEnv
    from dial_trl.envs.synthetic import synthetic_scenes

    scenes = synthetic_scenes(7, speed_range=(4.0, 14.0), rater_scores=torch.tensor([9.0, 6.0, 3.0]))
    one = SceneBanditEnv(scenes, 4, 3, seed=5)
    ranks = [SceneBanditEnv(scenes, 4, 3, seed=5, rank=r, world_size=2) for r in (0, 1)]
    assert ranks[0].batch_size == (2, 3)
    for _ in range(3):  # across an epoch boundary of the scene order (7 scenes, 4 per batch)
        ref = one.reset()
        got = [e.reset() for e in ranks]
        for key in (keys.SCENE_INDEX, keys.GROUP_ID, keys.STATE):
            assert torch.equal(torch.cat([g[key] for g in got]), ref[key]), key
    assert all(e.sampler_state()["groups_drawn"] == one.sampler_state()["groups_drawn"] == 12 for e in ranks)
    with pytest.raises(ValueError, match="do not divide over 2 processes"):
        SceneBanditEnv(scenes, 3, 3, rank=0, world_size=2)


@pytest.fixture(scope="module")
def smoke_sft(tmp_path_factory, smoke_benchmark):
    d = tmp_path_factory.mktemp("sft") / "run"
    args = ["--preset", "smoke", "--data.dataset", str(smoke_benchmark), "--optim.steps", "4", "--eval.every", "4"]
    _run([sys.executable, "recipes/sft.py", *args, "--run.dir", str(d), "--run.threads", "1", "--run.wandb", "false"])
    return d / "checkpoints" / "last.pt"


@pytest.mark.slow
def test_grpo_two_processes_and_resume_across_world_sizes(tmp_path, smoke_sft):
    """The 'random' strategy (every rank draws the global intents and noise), 4 scene groups, 2 minibatches
    drawn over the global batch (a rank holds 0, 1 or 2 groups of one). 1 process x 4 iterations vs one run in
    three segments: 2 processes to iteration 2, that checkpoint resumed in 1 process to 3, and that one resumed
    in 2 processes to 4. Weights agree within 1e-5, except the attention key biases (_split_key_biases), which
    stay within Adam's bound of one learning rate per update; the logged metrics are the one-process ones."""
    lr, iters, minibatches = 1e-4, 4, 2
    common = [
        "--preset",
        "smoke",
        "--init.sft_checkpoint",
        str(smoke_sft),
        "--groups.strategy",
        "random",
        "--groups.scenes_per_batch",
        "4",
        "--optim.minibatches",
        str(minibatches),
        "--optim.lr",
        str(lr),
        "--eval.every",
        "2",
        "--run.threads",
        "1",
        "--run.wandb",
        "false",
        "--run.collective_timeout_s",
        "300",
    ]
    script, seg = "recipes/grpo_multi_intent.py", [*common, "--run.dir", str(tmp_path / "seg")]
    _run([sys.executable, script, *common, "--optim.iterations", str(iters), "--run.dir", str(tmp_path / "one")])
    resume = ["--run.resume", "true", "--run.resume_override", "optim.iterations", "--optim.iterations"]
    _run(_torchrun(2, script, [*seg, "--optim.iterations", "2"]))
    _run([sys.executable, script, *seg, *resume, "3"])
    _run(_torchrun(2, script, [*seg, *resume, str(iters)]))
    one, one_key = _split_key_biases(_weights(tmp_path / "one"))
    seg_w, seg_key = _split_key_biases(_weights(tmp_path / "seg"))
    assert one_key and one.keys() == seg_w.keys()  # the model has attention layers: the split is not vacuous
    assert _max_diff(one, seg_w) <= 1e-5
    assert _max_diff(one_key, seg_key) <= lr * iters * minibatches  # Adam: at most lr per update
    got, ref = _metrics_by_step(tmp_path / "seg"), _metrics_by_step(tmp_path / "one")
    assert set(ref) <= set(got)  # (a segment's end adds an evaluation: at 3 here)
    for step, q in ref.items():  # the logged (reduced across ranks) metrics are the one-process ones
        for k in (
            "train/reward",
            "train/ratio_mean",
            "train/ratio_std",
            "train/ESS",
            "eval/rfs/full",  # the sharded evaluation: each rank decoded its share of the frames
            "eval/rfs/held_out",
            "eval/intent/accuracy",
            "eval/adherence/w1.5/overall",
        ):
            if k in q:
                assert got[step][k] == pytest.approx(q[k], rel=1e-4, abs=1e-6), (step, k)


@pytest.mark.slow
def test_grpo_scene_groups_must_divide_over_the_processes(tmp_path, smoke_sft):
    args = ["--preset", "smoke", "--init.sft_checkpoint", str(smoke_sft), "--groups.scenes_per_batch", "3"]
    err = _refused_by_two_processes("recipes/grpo_multi_intent.py", args, tmp_path / "r")
    assert "not divisible by the 2 processes" in err and "--groups.scenes_per_batch" in err


def _children(pid: int) -> list[int]:
    """The live processes whose parent is ``pid`` (from /proc)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid and fields[0] != "Z":
            out.append(int(stat.parent.name))
    return out


@pytest.mark.slow
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="parent-death signal: Linux")
def test_ranks_die_with_their_launcher(tmp_path, smoke_benchmark):
    """Killing torchrun's process group left its ranks (in their own sessions) running as orphans that held the
    run directory's lock and finished the run."""
    import os
    import signal
    import time

    from dial_trl.runtime.run_dir import RunDirLock

    run_dir = tmp_path / "run"
    args = ["--preset", "smoke", "--data.dataset", str(smoke_benchmark), "--optim.steps", "100000"]
    args += ["--run.dir", str(run_dir), "--run.threads", "1", "--run.wandb", "false", "--run.checkpoint_every", "5"]
    launcher = subprocess.Popen(
        _torchrun(2, "recipes/sft.py", args),
        cwd=ROOT,
        start_new_session=True,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    try:
        deadline = time.time() + 600
        while not (run_dir / "checkpoints" / "last.pt").exists():  # the ranks are training
            assert launcher.poll() is None and time.time() < deadline, launcher.stderr.read()[-3000:]
            time.sleep(1)
        ranks = _children(launcher.pid)
        assert len(ranks) == 2, ranks
        os.killpg(launcher.pid, signal.SIGKILL)
        launcher.wait(30)
        deadline = time.time() + 60
        while any(
            Path(f"/proc/{r}").exists() and (Path(f"/proc/{r}/stat").read_text().split()[2] != "Z") for r in ranks
        ):
            assert time.time() < deadline, f"ranks {ranks} outlived their launcher"
            time.sleep(0.5)
        lock = RunDirLock(run_dir)
        assert lock._stale(lock._holder())  # the next resume takes the lock over
    finally:
        if launcher.poll() is None:
            os.killpg(launcher.pid, signal.SIGKILL)
