"""dial_trl/reproduce/launchers.py: trainings on this machine or as submitit jobs (submitit's local executor here: a
process per job, no cluster), resumed when a job is signalled or fails, and SLURM's script for what was asked."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch

from dial_trl.reproduce.launchers import LocalLauncher, RecipeCommand, RecipeJob, SubmititLauncher

#: A stand-in recipe: it counts its segments in <run.dir>/segments, writes checkpoints/last.pt once it has
#: started, and then either finishes (a resumed segment, or --fail-first not due) or waits for Ctrl-C, on which it
#: "checkpoints" and exits 130 as the recipes do.
RECIPE = """
import signal, sys, time
from pathlib import Path
args = sys.argv[1:]
run = Path(args[args.index("--run.dir") + 1])
resume = "--run.resume" in args
(run / "checkpoints").mkdir(parents=True, exist_ok=True)
with open(run / "segments", "a") as f:
    f.write(("resume" if resume else "start") + "\\n")
if "--fail-first" in args and not resume:
    (run / "checkpoints" / "last.pt").write_text("half")
    sys.exit(3)
if "--wait" in args and not resume:
    stop = []
    signal.signal(signal.SIGINT, lambda *_: stop.append(1))
    (run / "checkpoints" / "last.pt").write_text("half")
    (run / "started").write_text("1")
    while not stop:
        time.sleep(0.05)
    sys.exit(130)
(run / "checkpoints" / "last.pt").write_text("done")
print("trained", flush=True)
"""


@pytest.fixture
def recipes(tmp_path: Path) -> Path:
    d = tmp_path / "recipes"
    d.mkdir()
    (d / "fake.py").write_text(RECIPE)
    return d


def test_a_command_resumes_when_the_run_has_a_checkpoint(tmp_path, recipes):
    cmd = RecipeCommand("fake.py", tmp_path / "runs" / "a", ("--x", "1"), recipes)
    assert cmd.argv() == [sys.executable, str(recipes / "fake.py"), "--x", "1", "--run.dir", str(cmd.run_dir)]
    (cmd.run_dir / "checkpoints").mkdir(parents=True)
    (cmd.run_dir / "checkpoints" / "last.pt").write_text("x")
    assert cmd.argv()[-2:] == ["--run.resume", "true"]  # resolved when it runs, not when it was made
    assert cmd.shown().startswith("recipes/fake.py --x 1 --run.dir")


def test_the_local_launcher_logs_and_names_a_failure(tmp_path, recipes):
    log = tmp_path / "logs" / "a.log"
    LocalLauncher(2).run(RecipeCommand("fake.py", tmp_path / "runs" / "a", (), recipes), log)
    assert "trained" in log.read_text() and log.read_text().startswith("$ recipes/fake.py")
    with pytest.raises(RuntimeError, match="exited with status 3; its log"):
        LocalLauncher(2).run(RecipeCommand("fake.py", tmp_path / "runs" / "b", ("--fail-first",), recipes), log)
    with pytest.raises(ValueError, match="jobs must be an integer"):
        LocalLauncher(0)


def test_a_submitit_job_that_fails_is_resubmitted_and_resumes(tmp_path, recipes):
    pytest.importorskip("submitit")
    run = tmp_path / "runs" / "b"
    launcher = SubmititLauncher(tmp_path / "submitit", cluster="local", cpus_per_job=1, timeout_min=5, retries=1)
    log = tmp_path / "logs" / "b.log"
    launcher.run(RecipeCommand("fake.py", run, ("--fail-first",), recipes), log)
    assert (run / "segments").read_text().split() == ["start", "resume"]  # two jobs, the second resumed
    assert (run / "checkpoints" / "last.pt").read_text() == "done"
    assert log.read_text().count("$ recipes/fake.py") == 2
    never = SubmititLauncher(tmp_path / "submitit2", cluster="local", cpus_per_job=1, timeout_min=5, retries=0)
    with pytest.raises(RuntimeError, match="failed 1 times as a submitit job; its log"):
        never.run(RecipeCommand("fake.py", tmp_path / "runs" / "c", ("--fail-first",), recipes), log)


def test_a_job_signalled_before_its_time_limit_checkpoints_is_requeued_and_resumes(tmp_path, recipes):
    """What SLURM does before a job's time limit, the local executor does too: it signals the job (here 10 s
    before a 20 s limit); the training gets Ctrl-C, exits after its checkpoint, and the requeued job resumes it."""
    pytest.importorskip("submitit")
    run = tmp_path / "runs" / "w"
    launcher = SubmititLauncher(tmp_path / "submitit", cluster="local", cpus_per_job=1)
    ex = launcher.executor("runs/w")
    ex._executor._internal_update_parameters(timeout_min=20 / 60, signal_delay_s=10)  # the local executor only
    job = ex.submit(RecipeJob(RecipeCommand("fake.py", run, ("--wait",), recipes), tmp_path / "w.log"))
    assert job.result() == 0
    assert (run / "segments").read_text().split() == ["start", "resume"]
    assert (run / "checkpoints" / "last.pt").read_text() == "done"
    assert "--run.resume true" in (tmp_path / "w.log").read_text().splitlines()[-2]


def test_slurm_gets_the_resources_asked_for(tmp_path, monkeypatch):
    """The sbatch script submitit would submit (nothing is submitted): partition, account, GPUs, CPUs, memory,
    time, array parallelism and the setup lines."""
    submitit = pytest.importorskip("submitit")
    monkeypatch.setattr(submitit.SlurmExecutor, "affinity", classmethod(lambda cls: 1))  # no srun here
    launcher = SubmititLauncher(
        tmp_path / "jobs",
        cluster="slurm",
        partition="gpu",
        account="dial",
        gpus_per_job=1,
        cpus_per_job=12,
        mem_gb=64,
        timeout_min=180,
        array_parallelism=16,
        setup=("source /shared/venv/bin/activate",),
    )
    script = launcher.executor("grpo/multi-s0")._executor._make_submission_file_text("python -c 0", "uid")
    for line in (
        "#SBATCH --partition=gpu",
        "#SBATCH --account=dial",
        "#SBATCH --gpus-per-node=1",
        "#SBATCH --cpus-per-task=12",
        "#SBATCH --mem=64GB",
        "#SBATCH --time=180",
        "#SBATCH --job-name=grpo-multi-s0",
        "#SBATCH --ntasks-per-node=1",
        "source /shared/venv/bin/activate",
    ):
        assert line in script, script
    assert launcher.threads() == 12 and launcher.parallel == 16
    ranks = SubmititLauncher(tmp_path / "jobs2", cluster="slurm", gpus_per_job=4, ranks_per_job=4, nodes_per_job=2)
    script = ranks.executor("sft/multi-node")._executor._make_submission_file_text("python -c 0", "uid")
    for line in ("#SBATCH --ntasks-per-node=4", "#SBATCH --nodes=2", "#SBATCH --gpus-per-node=4"):
        assert line in script, script


def test_bad_launcher_settings_are_refused():
    with pytest.raises(ValueError, match="cluster must be one of"):
        SubmititLauncher("x", cluster="pbs")
    with pytest.raises(ValueError, match="cpus_per_job must be an integer >= 1"):
        SubmititLauncher("x", cpus_per_job=0)


@pytest.mark.slow  # two smoke reports (~1.5 min each on 2 cores)
def test_the_smoke_report_through_submitit_equals_the_local_one(tmp_path):
    """``recipes/report.py --preset smoke --launcher submitit --launcher.cluster local`` (each training and each
    evaluation the cache lacks a submitit job, a process of its own) writes the report ``--launcher local --jobs 2``
    writes: every table and figure value equal (both give each training 1 torch thread); only the invocation and
    the wall times differ. Every run's metrics agree row by row too (times aside)."""
    pytest.importorskip("submitit")
    import json
    import os
    import subprocess

    root = Path(__file__).resolve().parents[2]

    def report(where: Path, *launcher: str) -> str:
        done = subprocess.run(
            [
                sys.executable,
                "recipes/report.py",
                "--preset",
                "smoke",
                "--runs_root",
                str(where / "runs"),
                "--reports_root",
                str(where / "reports"),
                *launcher,
            ],
            cwd=root,
            capture_output=True,
            text=True,
            timeout=1200,
            env={**os.environ, "WANDB_MODE": "disabled"},
        )
        assert done.returncode == 0, done.stderr[-3000:]
        text = (where / "reports" / "smoke" / "report.md").read_text().replace(str(where), "ROOT")
        body = text.split("## Wall time")[0]
        return "\n".join(line for line in body.splitlines() if not line.startswith("Generated "))

    local = report(tmp_path / "local", "--jobs", "2")
    jobs = report(
        tmp_path / "submitit",
        "--launcher",
        "submitit",
        "--launcher.cluster",
        "local",
        "--launcher.cpus_per_job",
        "1",
        "--launcher.array_parallelism",
        "2",
    )
    assert jobs == local
    assert (tmp_path / "submitit" / "runs" / "submitit" / "grpo-smoke-multi-s0").is_dir()  # they were jobs
    assert list((tmp_path / "submitit" / "runs" / "submitit" / "evaluations").glob("*_submitted.pkl"))  # these too

    def rows(where: Path, run: str) -> list[dict]:
        lines = (where / "runs" / run / "metrics.jsonl").read_text().splitlines()
        return [{k: v for k, v in json.loads(x).items() if not k.startswith("time")} for x in lines if x.strip()]

    for run in ("sft/smoke-default", "sft/smoke-default-uncond", "grpo/smoke-multi-s0", "grpo/smoke-none-s0"):
        assert rows(tmp_path / "submitit", run) == rows(tmp_path / "local", run), run


#: A stand-in recipe that records the process-group environment it was started with, one file per rank.
ENV_RECIPE = """
import json, os, sys
from pathlib import Path
args = sys.argv[1:]
run = Path(args[args.index("--run.dir") + 1])
run.mkdir(parents=True, exist_ok=True)
keys = ("RANK", "WORLD_SIZE", "LOCAL_RANK", "LOCAL_WORLD_SIZE", "MASTER_ADDR", "MASTER_PORT")
(run / f"env{os.environ['RANK']}.json").write_text(json.dumps({k: os.environ.get(k) for k in keys}))
print("rank", os.environ["RANK"], flush=True)
"""


def test_a_job_with_two_ranks_starts_each_as_torchrun_would(tmp_path, recipes):
    """ranks_per_job 2: two submitit tasks, each a rank of one training with torchrun's variables (ranks 0 and 1
    of world 2, one master for both), rank 1's output in its own log."""
    pytest.importorskip("submitit")
    (recipes / "env.py").write_text(ENV_RECIPE)
    run, log = tmp_path / "runs" / "d", tmp_path / "logs" / "d.log"
    launcher = SubmititLauncher(tmp_path / "submitit", cluster="local", cpus_per_job=1, ranks_per_job=2)
    launcher.run(RecipeCommand("env.py", run, (), recipes), log)
    import json

    envs = [json.loads((run / f"env{r}.json").read_text()) for r in (0, 1)]
    assert [(e["RANK"], e["LOCAL_RANK"], e["WORLD_SIZE"], e["LOCAL_WORLD_SIZE"]) for e in envs] == [
        ("0", "0", "2", "2"),
        ("1", "1", "2", "2"),
    ]
    assert envs[0]["MASTER_ADDR"] == envs[1]["MASTER_ADDR"] and envs[0]["MASTER_PORT"] == envs[1]["MASTER_PORT"]
    assert "rank 0" in log.read_text() and "rank 1" in (tmp_path / "logs" / "d.rank1.log").read_text()


@pytest.mark.slow
def test_a_two_rank_job_trains_as_torchrun_does(tmp_path, smoke_benchmark):
    """The smoke SFT as one submitit job of two ranks (the local executor's two processes, gloo) gives the weights
    of the same command under ``torchrun --standalone --nproc_per_node 2``, bit for bit."""
    import subprocess

    pytest.importorskip("submitit")
    from dial_trl.runtime.checkpoint import load_checkpoint

    root = Path(__file__).resolve().parents[2]
    args = ("--preset", "smoke", "--data.dataset", str(smoke_benchmark), "--optim.steps", "4")
    args += ("--run.threads", "1", "--run.wandb", "false", "--run.device", "cpu", "--eval.every", "100")
    launcher = SubmititLauncher(tmp_path / "submitit", cluster="local", cpus_per_job=1, ranks_per_job=2)
    launcher.run(RecipeCommand("sft.py", tmp_path / "job", args, root / "recipes"), tmp_path / "job.log")
    torchrun = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2"]
    done = subprocess.run(
        [*torchrun, "recipes/sft.py", *args, "--run.dir", str(tmp_path / "torchrun")],
        cwd=root,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    job, ref = (load_checkpoint(tmp_path / d / "checkpoints" / "last.pt") for d in ("job", "torchrun"))
    assert job["step"] == ref["step"] == 4
    assert job["model"].keys() == ref["model"].keys()
    for k in ref["model"]:
        assert torch.equal(job["model"][k], ref["model"][k]), k
    assert len((tmp_path / "job" / "machines.jsonl").read_text().splitlines()) == 1  # rank 0 alone wrote the run
