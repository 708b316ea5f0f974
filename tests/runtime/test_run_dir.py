"""Fault injection and bad input for run directories: strict resume and one writer per run."""

import json
import math
import os
import socket
import subprocess

import pytest

from dial_trl.runtime.checkpoint import load_checkpoint
from dial_trl.runtime.run_dir import LOCK_FILE, RunDirError, RunDirLock, check_resume

from ..recipes.test_sft import smoke_sft_argv


def dead_pid() -> int:
    p = subprocess.Popen(["true"])
    p.wait()
    return p.pid


@pytest.mark.skipif(not hasattr(os, "waitid"), reason="os.waitid: POSIX")
def test_a_killed_holder_not_yet_reaped_does_not_hold_the_lock(tmp_path):
    """A killed rank whose launcher died stays a zombie where the container's PID 1 does not reap orphans; its
    pid answers kill(0), so its lock once looked held for ever."""
    from dial_trl.runtime.run_dir import _process_start

    holder = subprocess.Popen(["sleep", "30"])
    try:
        start = _process_start(holder.pid)
        holder.kill()
        os.waitid(os.P_PID, holder.pid, os.WEXITED | os.WNOWAIT)  # exited, left unreaped: a zombie
        os.kill(holder.pid, 0)  # the pid still answers
        (tmp_path / LOCK_FILE).write_text(
            json.dumps({"pid": holder.pid, "host": socket.gethostname(), "start": start, "time": "t"})
        )
        lock = RunDirLock(tmp_path).acquire()
        assert json.loads((tmp_path / LOCK_FILE).read_text())["pid"] == os.getpid()
        lock.release()
    finally:
        holder.wait()


def test_a_full_disk_at_the_lock_is_one_error_and_leaves_no_temporary_file(tmp_path, monkeypatch):
    """A full disk when a resume took the lock: an OSError traceback, and a half-written .run.lock.tmp-PID left."""
    import errno
    from pathlib import Path

    real = Path.write_text

    def full(self, text, *a, **k):
        if self.name.startswith(f".{LOCK_FILE}.tmp-"):
            real(self, text[:3])  # part of it reached the disk
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(self, text, *a, **k)

    monkeypatch.setattr(Path, "write_text", full)
    (tmp_path / "notes").write_text("the run's files")
    with pytest.raises(RunDirError, match="disk holding .* is full"):
        RunDirLock(tmp_path).acquire()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes"]


def test_check_resume_lists_every_difference_and_allows_only_named_safe_fields():
    saved = {"lr": 5e-4, "batch_size": 64, "steps": 100, "resume": False, "cfg_weight": math.nan}
    new = {"lr": 0.05, "batch_size": 32, "steps": 200, "resume": True, "cfg_weight": math.nan}
    with pytest.raises(RunDirError) as err:
        check_resume(saved, new, overridable=("steps",), overrides=())
    msg = str(err.value)
    assert "lr: 0.0005 (checkpoint) -> 0.05 (now)" in msg and "batch_size: 64" in msg and "steps" in msg
    assert "--run.resume_override steps" in msg and "resume:" not in msg and "cfg_weight" not in msg
    same_but_steps = {**saved, "steps": 200}
    assert check_resume(saved, same_but_steps, ("steps",), ("steps",)) == {"steps": (100, 200)}
    with pytest.raises(RunDirError, match="not overridable"):
        check_resume(saved, saved, ("steps",), ("lr",))


def test_lock_refuses_a_live_writer_and_takes_over_a_dead_one(tmp_path):
    holder = subprocess.Popen(["sleep", "30"])
    try:
        from dial_trl.runtime.run_dir import _process_start

        (tmp_path / LOCK_FILE).write_text(
            json.dumps(
                {"pid": holder.pid, "host": socket.gethostname(), "start": _process_start(holder.pid), "time": "t"}
            )
        )
        with pytest.raises(RunDirError, match=f"in use by pid {holder.pid}"):
            RunDirLock(tmp_path).acquire()
    finally:
        holder.kill()
        holder.wait()
    (tmp_path / LOCK_FILE).write_text(json.dumps({"pid": dead_pid(), "host": socket.gethostname(), "start": "1"}))
    (tmp_path / "checkpoints").mkdir()
    litter = tmp_path / "checkpoints" / ".last.pt.tmp-99999"
    litter.write_bytes(b"")
    lock = RunDirLock(tmp_path).acquire()  # stale: taken over, and the dead writer's temp file removed
    assert json.loads((tmp_path / LOCK_FILE).read_text())["pid"] == os.getpid()
    assert not litter.exists()
    lock.release()
    assert not (tmp_path / LOCK_FILE).exists()
    (tmp_path / LOCK_FILE).write_text(json.dumps({"pid": 1, "host": "elsewhere", "start": "1"}))
    with pytest.raises(RunDirError, match="elsewhere"):  # another host's lock is never broken automatically
        RunDirLock(tmp_path).acquire()


@pytest.fixture(scope="module")
def sft_run(tmp_path_factory, smoke_benchmark, load_recipe):
    """One in-process smoke SFT run (40 steps) to resume, lock and break."""
    sft = load_recipe("sft")
    run = tmp_path_factory.mktemp("faults") / "sft"
    sft.main(
        [
            *smoke_sft_argv(smoke_benchmark, run),
            "--run.checkpoint_every",
            "10",
        ]
    )
    return sft, run, smoke_benchmark


def test_resume_with_changed_settings_is_refused_before_anything_is_written(sft_run, capsys):
    sft, run, bench = sft_run
    before = {f: (run / f).read_bytes() for f in ("config.json", "metrics.jsonl", "machines.jsonl")}
    args = [
        "--preset",
        "smoke",
        "--data.dataset",
        str(bench),
        "--run.dir",
        str(run),
        "--run.wandb",
        "false",
        "--run.resume",
        "true",
    ]
    with pytest.raises(SystemExit) as err:
        sft.main([*args, "--run.checkpoint_every", "10", "--optim.lr", "0.05", "--optim.batch_size", "8"])
    assert "optim.lr: 0.0005 (checkpoint) -> 0.05 (now)" in str(err.value.code)
    assert "optim.batch_size: 16 (checkpoint) -> 8 (now)" in str(err.value.code)
    assert {f: (run / f).read_bytes() for f in before} == before  # config.json was not rewritten
    # a safe field, named explicitly, is accepted and logged
    sft.main([*args, "--run.checkpoint_every", "10", "--optim.steps", "42", "--run.resume_override", "optim.steps"])
    change = json.loads((run / "config_changes.jsonl").read_text().splitlines()[-1])
    assert change["step"] == 40 and change["changes"] == {"optim.steps": {"from": 40, "to": 42}}
    assert json.loads((run / "config.json").read_text())["optim"]["steps"] == 42
    assert load_checkpoint(run / "checkpoints" / "last.pt")["step"] == 42


def test_a_second_writer_is_refused_naming_the_holder(sft_run):
    sft, run, bench = sft_run
    holder = subprocess.Popen(["sleep", "30"])
    try:
        from dial_trl.runtime.run_dir import _process_start

        (run / LOCK_FILE).write_text(
            json.dumps(
                {"pid": holder.pid, "host": socket.gethostname(), "start": _process_start(holder.pid), "time": "t"}
            )
        )
        rows = (run / "metrics.jsonl").read_text()
        with pytest.raises(SystemExit) as err:
            sft.main(
                [
                    "--preset",
                    "smoke",
                    "--data.dataset",
                    str(bench),
                    "--run.dir",
                    str(run),
                    "--run.wandb",
                    "false",
                    "--run.resume",
                    "true",
                    "--run.checkpoint_every",
                    "10",
                    "--optim.steps",
                    "42",
                ]
            )
        assert f"in use by pid {holder.pid}" in str(err.value.code)
        assert (run / "metrics.jsonl").read_text() == rows  # nothing logged twice
    finally:
        holder.kill()
        holder.wait()
        (run / LOCK_FILE).unlink(missing_ok=True)


def test_a_fresh_run_never_writes_into_a_directory_holding_what_it_did_not_write(tmp_path, monkeypatch):
    """A fresh run replaced a best.pt (no last.pt) and truncated its metrics.jsonl, overwrote a user's own
    config.json and metrics.jsonl, and `--run.dir .` wrote run files into the checkout."""
    from dial_trl.runtime.run_dir import RunDirError, prepare_run_dir

    results = tmp_path / "results"
    (results / "checkpoints").mkdir(parents=True)
    (results / "checkpoints" / "best.pt").write_bytes(b"a run's best checkpoint")
    (results / "metrics.jsonl").write_text('{"step": 1}\n' * 64)
    (results / "machines.jsonl").write_text("{}\n")
    with pytest.raises(RunDirError, match="best.pt"):
        prepare_run_dir(results, resume=False)
    assert (results / "metrics.jsonl").read_text().count("\n") == 64
    users = tmp_path / "mine"
    users.mkdir()
    (users / "config.json").write_text('{"my": "settings"}')
    (users / "metrics.jsonl").write_text('{"mine": 1}\n')
    with pytest.raises(RunDirError, match="config.json"):
        prepare_run_dir(users, resume=False)
    notes = tmp_path / "notes"
    notes.mkdir()
    (notes / "todo.txt").write_text("x")
    with pytest.raises(RunDirError, match="todo.txt"):
        prepare_run_dir(notes, resume=False)
    monkeypatch.chdir(tmp_path)
    with pytest.raises(RunDirError, match="working directory"):
        prepare_run_dir(".", resume=False)
    # what a fresh run may start over: nothing, an empty directory, or a run of its own killed before a checkpoint
    killed = tmp_path / "killed"
    (killed / "checkpoints").mkdir(parents=True)
    for name in ("config.json", "metrics.jsonl", "machines.jsonl", "wandb_id"):
        (killed / name).write_text("{}\n")
    (killed / "wandb").mkdir()
    for d in (tmp_path / "new", killed):
        _, lock = prepare_run_dir(d, resume=False)
        lock.release()


def test_a_grpo_run_killed_between_its_first_best_and_last_checkpoints_starts_over(tmp_path):
    """A GRPO run SIGKILLed after its iteration-0 best.pt and before its first last.pt could neither restart (its
    best.pt counted as another's file) nor resume (no last.pt), and the report hit the same wall. Its best.pt holds
    nothing trained: a fresh run starts over it. A best.pt of a later iteration is still kept and refused."""
    from dial_trl.runtime.checkpoint import save_checkpoint
    from dial_trl.runtime.run_dir import RunDirError, prepare_run_dir

    run = tmp_path / "grpo"
    (run / "checkpoints").mkdir(parents=True)
    for name in ("config.json", "metrics.jsonl", "machines.jsonl"):
        (run / name).write_text("{}\n")
    save_checkpoint(run / "checkpoints" / "best.pt", {"kind": "grpo", "iteration": 0})
    _, lock = prepare_run_dir(run, resume=False)
    lock.release()
    save_checkpoint(run / "checkpoints" / "best.pt", {"kind": "grpo", "iteration": 40})
    with pytest.raises(RunDirError, match="best.pt"):
        prepare_run_dir(run, resume=False)


def test_a_moved_run_directory_and_moved_data_resume(sft_run, tmp_path):
    """A copied or moved run directory could not be resumed ("run.dir differs", not overridable), nor a run whose
    dataset moved: the directory is the run, and the data is verified by its content hash."""
    import shutil

    sft, run, bench = sft_run
    moved, data = tmp_path / "elsewhere" / "sft", tmp_path / "data-moved"
    shutil.copytree(run, moved)
    shutil.copytree(bench, data)
    before = load_checkpoint(moved / "checkpoints" / "last.pt")["step"]
    argv = smoke_sft_argv(data, moved, "--run.resume", "true", "--run.checkpoint_every", "10")
    sft.main([*argv, "--optim.steps", str(before + 2), "--run.resume_override", "optim.steps", "data.dataset"])
    assert load_checkpoint(moved / "checkpoints" / "last.pt")["step"] == before + 2
    assert json.loads((moved / "config.json").read_text())["run"]["dir"] == str(moved)


RACER = """
import json, sys, time
from dial_trl.runtime import run_dir as rd
original = rd.RunDirLock._stale
def slow(self, holder):  # the window between reading a stale lock and removing it, widened
    verdict = original(self, holder)
    time.sleep(0.6)
    return verdict
rd.RunDirLock._stale = slow
try:
    rd.RunDirLock(sys.argv[1]).acquire()
except rd.RunDirError:
    print("refused", flush=True)
    sys.exit(0)
print("held", flush=True)
time.sleep(2.0)  # still alive while the other contender decides
"""


def test_two_processes_taking_over_one_stale_lock_never_both_hold_it(tmp_path):
    """Stale-lock takeover raced: B, acting on its stale read, deleted A's fresh live lock and both believed they
    held the directory. The takeover is now serialised (flock), so exactly one of two contenders holds it."""
    import subprocess
    import sys

    run = tmp_path / "run"
    run.mkdir()
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    from dial_trl.runtime.run_dir import LOCK_FILE, _process_start

    stale = {"pid": dead.pid, "host": __import__("socket").gethostname(), "start": _process_start(dead.pid)}
    (run / LOCK_FILE).write_text(__import__("json").dumps({**stale, "start": stale["start"] or 1.0, "time": "then"}))
    procs = [
        subprocess.Popen([sys.executable, "-c", RACER, str(run)], stdout=subprocess.PIPE, text=True) for _ in range(2)
    ]
    outcomes = sorted(p.communicate(timeout=60)[0].strip().splitlines()[-1:] for p in procs)
    outcomes = [o[0] if o else "crashed" for o in outcomes]
    assert outcomes == ["held", "refused"], outcomes


def test_only_a_killed_writers_own_temporaries_are_removed(tmp_path):
    """A fresh run deleted the user's .draft.tmp-2024 (any .*.tmp-* counted as its own), and a lock holder deleted
    a live contender's lock temporary. Only temporaries of the run's own files whose writer is gone are removed."""
    import subprocess
    import sys

    from dial_trl.runtime.run_dir import remove_stale_temp_files

    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    (tmp_path / "checkpoints").mkdir()
    stale = tmp_path / "checkpoints" / f".last.pt.tmp-{dead.pid}"
    users = tmp_path / ".draft.tmp-2024"
    live = tmp_path / f".run.lock.tmp-{os.getpid()}"
    for f in (stale, users, live):
        f.write_text("x")
    assert remove_stale_temp_files(tmp_path) == [stale]
    assert users.exists() and live.exists() and not stale.exists()
