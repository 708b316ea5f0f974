"""Where a driver's trainings run: on this machine (:class:`LocalLauncher`, processes side by side, as
``recipes/report.py --jobs N`` always did) or as cluster jobs through submitit (:class:`SubmititLauncher`: SLURM, or
submitit's local executor, which runs each job as a process of its own on this machine). Not a paper concept: DIAL's
comparisons are tens of trainings, each a GPU job on real WOD-E2E data.

A launcher runs one :class:`RecipeCommand` at a time per call of :meth:`run`, blocking until it has finished, and
raises ``RuntimeError`` naming the log when it failed; the scheduling around it (which run waits for which, reuse of
finished runs, the checks of data and parents) stays in :func:`dial_trl.reproduce.orchestration.run_recipes`, the
same for every launcher. What a launcher decides: how many runs may be in flight (:attr:`parallel`) and how many
torch threads each gets (:meth:`threads`).

submitit does the submission, the job state and its logs; the project only maps a run to a job
(:class:`RecipeJob`). The command is resolved when the job *starts*, not when it is submitted: a run with a last
checkpoint is resumed (``--run.resume true``), so a resubmitted job — preempted, timed out, or failed and retried —
continues its run instead of refusing to start over it. When SLURM (or the local executor's test hook) signals a
job before its time runs out, :meth:`RecipeJob.checkpoint` sends the training Ctrl-C, which makes it finish its step,
write its checkpoint and exit, and submitit requeues the job; the requeued job resumes from that checkpoint.
"""

from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Protocol

from dial_trl.runtime.run_dir import CHECKPOINT_DIR, LAST

#: Exit status of a training that stopped on Ctrl-C after writing its checkpoint (dial_trl.runtime.cli).
INTERRUPTED = 130
CLUSTERS = ("slurm", "local", "debug")  # submitit's executors: SLURM, local processes, in-process (debugging)


@dataclasses.dataclass(frozen=True)
class RecipeCommand:
    """``python <recipes_dir>/<script> <args> --run.dir <run_dir>``, with ``--run.resume true`` added when the run
    directory holds a last checkpoint at the moment the command is resolved (:meth:`argv`)."""

    script: str
    run_dir: Path
    args: tuple[str, ...]
    recipes_dir: Path

    def argv(self, python: str | None = None) -> list[str]:
        resume = (self.run_dir / CHECKPOINT_DIR / LAST).exists()
        cmd = [
            python or sys.executable,
            str(self.recipes_dir / self.script),
            *self.args,
            "--run.dir",
            str(self.run_dir),
        ]
        return cmd + (["--run.resume", "true"] if resume else [])

    def shown(self) -> str:
        return " ".join([f"recipes/{self.script}", *self.argv()[2:]])


def failure(command: RecipeCommand, code: int, log: Path) -> RuntimeError:
    """The error of a failed training: its exit status and the end of its log."""
    tail = "".join(log.read_text(errors="replace").replace("\r", "\n").splitlines(keepends=True)[-15:])
    return RuntimeError(
        f"recipes/{command.script} into {command.run_dir} exited with status {code}; its log {log} ends:\n{tail}"
    )


def available_cpus() -> int:
    """CPUs this process may run on (the affinity mask where the OS has one, else ``os.cpu_count()``)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # macOS, Windows
        return os.cpu_count() or 1


def threads_per_job(jobs: int, cpus: int | None = None) -> int:
    """Torch threads for each of ``jobs`` side-by-side trainings: the available CPUs shared out, at least 1."""
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise ValueError(f"jobs must be an integer >= 1, got {jobs!r}")
    return max(1, (available_cpus() if cpus is None else cpus) // jobs)


class Launcher(Protocol):
    """What :func:`~dial_trl.reproduce.orchestration.run_recipes` needs of a launcher."""

    name: str
    parallel: int

    def threads(self) -> int: ...

    def run(self, command: RecipeCommand, log: Path | None) -> None: ...


class LocalLauncher:
    """Trainings as child processes of this one: ``jobs`` side by side, each with ``cpus // jobs`` torch threads;
    with ``log`` its output is appended to that file, without, it goes to this terminal."""

    name = "local"

    def __init__(self, jobs: int = 1) -> None:
        if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
            raise ValueError(f"jobs must be an integer >= 1, got {jobs!r}")
        self.parallel = jobs

    def threads(self) -> int:
        return threads_per_job(self.parallel)

    def run(self, command: RecipeCommand, log: Path | None) -> None:
        if log is None:
            subprocess.run(command.argv(), check=True)
            return
        code = _run_logged(command, log)
        if code != 0:
            raise failure(command, code, log)


def _run_logged(
    command: RecipeCommand, log: Path, started: list | None = None, env: Mapping[str, str] | None = None
) -> int:
    """Run ``command`` with its output appended to ``log`` (after a ``$ command`` line); its exit status. The
    process is appended to ``started`` while it runs (for :meth:`RecipeJob.checkpoint`); ``env``: its environment
    (default: this process's)."""
    log.parent.mkdir(parents=True, exist_ok=True)
    with log.open("a") as f:
        f.write(f"$ {command.shown()}\n")
        f.flush()
        proc = subprocess.Popen(command.argv(), stdout=f, stderr=subprocess.STDOUT, env=env)
        if started is not None:
            started.append(proc)
        try:
            return proc.wait()
        finally:
            if started is not None:
                started.remove(proc)


def _reaped(proc: subprocess.Popen, timeout_s: float) -> bool:
    """Wait up to ``timeout_s`` for ``proc`` to exit. Not ``proc.wait``: this runs in a signal handler that
    interrupted ``proc.wait`` on the same thread, which holds the lock ``wait`` would take, so it would never see
    the exit."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            pid, status = os.waitpid(proc.pid, os.WNOHANG)
        except ChildProcessError:  # reaped already
            return True
        if pid:
            proc.returncode = os.waitstatus_to_exitcode(status)
            return True
        time.sleep(0.05)
    return False


def rank_log(log: Path, rank: int) -> Path:
    """Where rank ``rank`` of a multi-process job writes: rank 0 to ``log`` itself, rank r to ``<stem>.rank<r>``."""
    return log if rank == 0 else log.with_name(f"{log.stem}.rank{rank}{log.suffix}")


def torch_distributed_env() -> tuple[dict[str, str], int]:
    """This submitit task's process-group environment as torchrun would set it (``MASTER_ADDR``, ``MASTER_PORT``,
    ``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``, ``LOCAL_WORLD_SIZE``: submitit's task count and this task's rank; the
    master the job's first node) → (the environment for the training, its rank). Every GPU of the node stays
    visible: the recipes pick theirs by local rank (dial_trl/runtime/distributed.py)."""
    from submitit.helpers import TorchDistributedEnvironment

    dist = TorchDistributedEnvironment()
    group = {
        "MASTER_ADDR": dist.master_addr,
        "MASTER_PORT": dist.master_port,
        "RANK": dist.rank,
        "WORLD_SIZE": dist.world_size,
        "LOCAL_RANK": dist.local_rank,
        "LOCAL_WORLD_SIZE": dist.local_world_size,
    }
    return {**os.environ, **{k: str(v) for k, v in group.items()}}, dist.rank


class RecipeJob:
    """The callable a submitit job runs: one training (:class:`RecipeCommand`), its output appended to ``log``.

    Returns the exit status 0, or raises ``RuntimeError`` with the log's end (submitit then marks the job failed).
    submitit calls :meth:`checkpoint` when the job is signalled before its time limit (preemption, timeout): the
    training gets Ctrl-C, writes its checkpoint and exits, and the job is requeued to resume it.

    ``distributed``: the job has several tasks (submitit's ``tasks_per_node`` × ``nodes``), each one rank of one
    training — what ``torchrun`` would start, with the rank and world size from submitit's task count
    (:func:`torch_distributed_env`); rank r > 0 logs to :func:`rank_log`."""

    def __init__(
        self, command: RecipeCommand, log: Path, stop_wait_s: float = 600.0, *, distributed: bool = False
    ) -> None:
        self.command, self.log, self.stop_wait_s, self.distributed = command, Path(log), stop_wait_s, distributed
        self._running: list[subprocess.Popen] = []

    def __call__(self) -> int:
        env, log = None, self.log
        if self.distributed:
            env, rank = torch_distributed_env()
            log = rank_log(self.log, rank)
        code = _run_logged(self.command, log, self._running, env)
        if code != 0:
            raise failure(self.command, code, log)
        return 0

    def checkpoint(self, *args: Any, **kwargs: Any) -> Any:
        """Stop the training at its next step boundary (it checkpoints on Ctrl-C) and resubmit this job."""
        from submitit.helpers import DelayedSubmission

        for proc in list(self._running):
            proc.send_signal(signal.SIGINT)
            if not _reaped(proc, self.stop_wait_s):  # its last checkpoint is still there: the resume starts from it
                proc.kill()
                _reaped(proc, 30.0)
        return DelayedSubmission(RecipeJob(self.command, self.log, self.stop_wait_s, distributed=self.distributed))

    def __getstate__(self) -> dict[str, Any]:  # pickled by submitit: without the live process
        return {
            "command": self.command,
            "log": self.log,
            "stop_wait_s": self.stop_wait_s,
            "distributed": self.distributed,
        }

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update({"distributed": False, **state})
        self._running = []


class SubmititLauncher:
    """Trainings as submitit jobs, one job per training (``cpus_per_job`` CPUs and ``gpus_per_job`` GPUs per node),
    at most ``array_parallelism`` in flight. ``ranks_per_job`` > 1 or ``nodes_per_job`` > 1 makes each training a
    multi-process one, as under ``torchrun``: submitit starts ``ranks_per_job`` tasks on each of ``nodes_per_job``
    nodes, each task one rank (:class:`RecipeJob` with ``distributed``), ``cpus_per_job`` CPUs per task.
    ``cluster``: ``slurm`` (sbatch; ``partition`` and ``account`` are passed to it), ``local`` (submitit's local
    executor: each job a process of its own on this machine, the way to try a cluster setup without one) or
    ``debug`` (in this process). Job folders (submission scripts, submitit's
    logs, pickled results) go under ``folder/<run name>/``, which must be on a path the cluster's nodes share with
    this machine, as must the run directories and the checkout. A job that fails is submitted again up to
    ``retries`` times (each new job resumes the run from its last checkpoint); preempted and timed-out jobs are
    requeued by submitit itself (at most ``max_timeouts`` times)."""

    name = "submitit"

    def __init__(
        self,
        folder: str | Path,
        *,
        cluster: str = "slurm",
        partition: str = "",
        account: str = "",
        gpus_per_job: int = 0,
        cpus_per_job: int = 8,
        mem_gb: float = 32.0,
        timeout_min: int = 240,
        array_parallelism: int = 64,
        retries: int = 1,
        max_timeouts: int = 3,
        setup: tuple[str, ...] = (),
        ranks_per_job: int = 1,
        nodes_per_job: int = 1,
    ) -> None:
        if cluster not in CLUSTERS:
            raise ValueError(f"cluster must be one of {', '.join(CLUSTERS)}, got {cluster!r}")
        for what, value, low in (
            ("cpus_per_job", cpus_per_job, 1),
            ("gpus_per_job", gpus_per_job, 0),
            ("timeout_min", timeout_min, 1),
            ("array_parallelism", array_parallelism, 1),
            ("retries", retries, 0),
            ("max_timeouts", max_timeouts, 0),
            ("ranks_per_job", ranks_per_job, 1),
            ("nodes_per_job", nodes_per_job, 1),
        ):
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ValueError(f"{what} must be an integer >= {low}, got {value!r}")
        if mem_gb <= 0:
            raise ValueError(f"mem_gb must be > 0, got {mem_gb!r}")
        self.folder, self.cluster = Path(folder), cluster
        self.partition, self.account, self.setup = partition, account, tuple(setup)
        self.gpus_per_job, self.cpus_per_job, self.mem_gb = gpus_per_job, cpus_per_job, mem_gb
        self.ranks_per_job, self.nodes_per_job = ranks_per_job, nodes_per_job
        self.timeout_min, self.parallel, self.retries, self.max_timeouts = (
            timeout_min,
            array_parallelism,
            retries,
            max_timeouts,
        )

    def threads(self) -> int:
        return self.cpus_per_job

    def executor(self, name: str) -> Any:
        """A submitit ``AutoExecutor`` for the run ``name`` with this launcher's resources."""
        try:
            import submitit
        except ImportError:
            raise RuntimeError(
                "--launcher submitit needs the submitit package: pip install 'dial-trl[cluster]'"
            ) from None
        ex = submitit.AutoExecutor(
            folder=self.folder / name.replace("/", "-"), cluster=self.cluster, slurm_max_num_timeout=self.max_timeouts
        )
        params: dict[str, Any] = {
            "name": name.replace("/", "-"),
            "timeout_min": self.timeout_min,
            "cpus_per_task": self.cpus_per_job,
            "tasks_per_node": self.ranks_per_job,
            "nodes": self.nodes_per_job,
            "mem_gb": self.mem_gb,
            "slurm_array_parallelism": self.parallel,
        }
        if self.gpus_per_job:
            params["gpus_per_node"] = self.gpus_per_job
        if self.partition:
            params["slurm_partition"] = self.partition
        if self.account:
            params["slurm_account"] = self.account
        if self.setup:
            params["slurm_setup"] = list(self.setup)
        ex.update_parameters(**params)
        return ex

    def run(self, command: RecipeCommand, log: Path | None) -> None:
        if log is None:
            raise ValueError("a submitit launcher needs a log file per run (run_recipes' log_dir)")
        name = f"{command.run_dir.parent.name}/{command.run_dir.name}"
        ex, errors = self.executor(name), []
        for attempt in range(1 + self.retries):
            job = ex.submit(RecipeJob(command, log, distributed=self.ranks_per_job * self.nodes_per_job > 1))
            print(f"[report] {name}: submitit job {job.job_id} ({self.cluster}, attempt {attempt + 1})", flush=True)
            try:
                job.results()  # every task's (a multi-rank job has one per rank)
                return
            except Exception as err:  # submitit's FailedJobError / UncompletedJobError, or our RuntimeError
                errors.append(
                    f"job {job.job_id}: {' '.join(str(err).split())[-300:]} (submitit log {job.paths.stdout})"
                )
                time.sleep(0.1)
        raise RuntimeError(
            f"recipes/{command.script} into {command.run_dir} failed {len(errors)} times as a submitit job; its log "
            f"{log}; " + "; ".join(errors)
        )

    def map_groups(self, fn: Any, groups: Sequence[Any], *, name: str, desc: str) -> list[Any]:
        """``fn(group)`` for every group, each as a job of its own (at most :attr:`parallel` in flight), with a
        progress bar over the groups; a failed group is submitted again up to ``retries`` times (``fn`` must
        resume: e.g. :func:`dial_trl.wod.convert.write_parts` skips finished parts). Returns the results in
        order; ``RuntimeError`` naming every group that failed each time, with its submitit log."""
        from tqdm import tqdm

        ex = self.executor(name)
        results: dict[int, Any] = {}
        failed: dict[int, str] = {}
        todo = list(range(len(groups)))
        with tqdm(total=len(groups), desc=desc, unit="job", dynamic_ncols=True) as bar:
            for attempt in range(1 + self.retries):
                failed = {}
                for start in range(0, len(todo), self.parallel):
                    batch = todo[start : start + self.parallel]
                    jobs = {i: ex.submit(fn, groups[i]) for i in batch}
                    for i, job in jobs.items():
                        try:
                            results[i] = job.result()
                            bar.update(1)
                        except Exception as err:
                            failed[i] = f"{' '.join(str(err).split())[-300:]} (submitit log {job.paths.stdout})"
                        bar.set_postfix(failed=len(failed), attempt=attempt + 1, refresh=True)
                todo = sorted(failed)
                if not todo:
                    break
        if failed:
            raise RuntimeError(
                f"{len(failed)} of {len(groups)} jobs of {name} failed {1 + self.retries} times: "
                + "; ".join(f"group {i}: {why}" for i, why in failed.items())
            )
        return [results[i] for i in range(len(groups))]
