"""Run directories: one writer at a time, nothing half-written, and resumes that cannot mix settings.

A run directory holds ``config.json`` (the resolved config of the latest segment), ``metrics.jsonl``,
``machines.jsonl`` (one line per start or resume), ``config_changes.jsonl`` (fields changed on resume with
``--run.resume_override``), ``checkpoints/`` and ``run.lock``. The guarantees, each tested in
``tests/runtime/test_run_dir.py``:

* **One writer.** :class:`RunDirLock` creates ``run.lock`` exclusively (pid, host, process start time). A second
  process is refused with a message naming the holder. A lock whose process is gone (same host, pid dead or
  reused) is stale and taken over; a lock from another host is never broken automatically.
* **Validate before writing.** :func:`check_resume` compares the checkpoint's config with the new one and refuses
  any difference except the fields a recipe declares safe *and* the user names with ``--run.resume_override``;
  ``config.json`` is written (atomically) only after that.
* **Nothing half-written.** :func:`atomic_write_text` (temporary file + ``os.replace``) for config and metrics;
  temporary files left by a killed writer (``.NAME.tmp-PID``) are removed when the next writer takes the lock.

Why not ``filelock``: its ``FileLock`` (``flock``) is released when the holder dies, but says nothing about who
holds it, and its ``SoftFileLock`` leaves a killed holder's lock for ever. A run directory needs both a message
naming the holder (pid, host, start time) and a stale lock taken over after SIGKILL, and refuses to break a lock
held from another host on a shared file system; a dataset build, where no holder needs naming, uses ``flock``
directly (:func:`dial_trl.benchmark.build.build_lock`).
"""

from __future__ import annotations

import atexit
import contextlib
import errno
import json
import math
import os
import re
import socket
import time
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path
from typing import Any

import psutil

from dial_trl.files import protected_path

LOCK_FILE = "run.lock"
CONFIG_FILE = "config.json"
CONFIG_CHANGES_FILE = "config_changes.jsonl"
#: Fields that never affect what a run computes: how it resumes, and the preset label (its values are compared).
#: A dotted name (``run.resume``) matches by its last part.
NEVER_COMPARED = frozenset({"resume", "resume_override", "preset", "run.dir"})  # the directory resumed is the run


class RunDirError(RuntimeError):
    """A run directory would be silently reused, overwritten, shared or mixed."""


def _process_start(pid: int) -> str | None:
    """The start time of ``pid`` (seconds since the epoch, as psutil reads it from the OS), to tell a live pid from
    a reused one; None when there is no such process."""
    try:
        return f"{psutil.Process(pid).create_time():.2f}"
    except (psutil.NoSuchProcess, psutil.AccessDenied, ValueError):
        return None


def _zombie(pid: int) -> bool:
    """Whether ``pid`` has exited but was not reaped yet (a zombie): it holds nothing any more. A killed process
    whose parent is gone stays so where the container's PID 1 does not reap orphans."""
    try:
        return psutil.Process(pid).status() == psutil.STATUS_ZOMBIE
    except (psutil.NoSuchProcess, psutil.AccessDenied, ValueError):
        return False


def _alive(pid: int, start: str | None) -> bool:
    """Whether the lock holder ``pid`` started at ``start`` still runs. A ``start`` in another format (clock ticks
    since boot, as locks written before psutil recorded it) cannot tell a reused pid: the pid alone decides."""
    if not psutil.pid_exists(pid) or _zombie(pid):
        return False
    now = _process_start(pid)
    return start is None or "." not in start or now is None or now == start


@contextlib.contextmanager
def _guard(directory: Path) -> Iterator[None]:
    """An exclusive ``flock`` on the run directory itself for the duration (released when the process dies; no file
    is created, so a refused start leaves nothing); without ``fcntl`` (Windows) nothing: concurrent starts in one
    directory are then the caller's to avoid."""
    try:
        import fcntl
    except ImportError:
        yield
        return
    fd = os.open(directory, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # closing releases the flock


class RunDirLock:
    """Exclusive ownership of a run directory by one process (see module doc).

    Use as a context manager or call :meth:`acquire` / :meth:`release`; the lock is also released at interpreter
    exit. After SIGKILL the file stays and the next process on the same host finds it stale.
    """

    def __init__(self, run_dir: str | Path):
        self.run_dir = Path(run_dir)
        self.path = self.run_dir / LOCK_FILE
        self.held = False

    def _holder(self) -> dict[str, Any] | None:
        try:
            return json.loads(self.path.read_text())
        except (OSError, json.JSONDecodeError):
            return None

    def _stale(self, holder: dict[str, Any] | None) -> bool:
        """Whether the lock can be taken: its holder is gone, or it is this very process (a recipe's ``main``
        called again in one interpreter, e.g. resumed from a notebook or a test)."""
        if holder is None:  # unreadable: written by an older version or damaged; our own writes are atomic
            return True
        if holder.get("host") != socket.gethostname():
            return False
        pid = int(holder.get("pid", -1))
        if pid == os.getpid() and holder.get("start") == _process_start(pid):
            return True
        return not _alive(pid, holder.get("start"))

    def acquire(self) -> RunDirLock:
        self.run_dir.mkdir(parents=True, exist_ok=True)
        me = {
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "start": _process_start(os.getpid()),
            "time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        }
        tmp = self.run_dir / f".{LOCK_FILE}.tmp-{os.getpid()}"
        try:
            try:
                tmp.write_text(json.dumps(me))
            except OSError as err:
                if err.errno != errno.ENOSPC:
                    raise
                raise RunDirError(
                    f"the disk holding {self.run_dir} is full: not even its lock could be written. Free some space "
                    "and rerun (nothing of the run was changed)"
                ) from None
            with _guard(self.run_dir):  # two contenders for a stale lock take turns: the second sees a live one
                return self._take(tmp)
        finally:
            tmp.unlink(missing_ok=True)

    def _take(self, tmp: Path) -> RunDirLock:
        """Link ``tmp`` (this process's lock record) into place, taking over a stale lock; under the guard."""
        for _ in range(3):
            try:
                os.link(tmp, self.path)  # atomic, fails if the lock exists; the content is complete
            except FileExistsError:
                holder = self._holder()
                if not self._stale(holder):
                    raise RunDirError(
                        f"{self.run_dir} is in use by pid {holder.get('pid')} on {holder.get('host')} "
                        f"(since {holder.get('time')}): one writer per run directory. Wait for it to finish, "
                        f"or use another --run.exp_name / --run.dir. If that process is gone (another machine "
                        f"that crashed), delete {self.path}."
                    ) from None
                if holder is None or holder.get("pid") != os.getpid():
                    print(f"[run] removing stale lock {self.path} (pid {holder.get('pid') if holder else '?'} is gone)")
                self.path.unlink(missing_ok=True)
                continue
            self.held = True
            atexit.register(self.release)
            remove_stale_temp_files(self.run_dir)
            return self
        raise RunDirError(f"could not take the lock {self.path}")

    def release(self) -> None:
        if self.held:
            holder = self._holder()
            if holder is not None and holder.get("pid") == os.getpid():
                self.path.unlink(missing_ok=True)
            self.held = False

    def __enter__(self) -> RunDirLock:
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()


def remove_stale_temp_files(run_dir: str | Path) -> list[Path]:
    """Remove the temporaries a killed writer left under ``run_dir``: ``.NAME.tmp-PID`` where NAME is a file the
    run writes (:data:`TEMP_OWNERS`) and process PID is gone. A file of another name (the user's
    ``.draft.tmp-2024``) or of a live process (a contender for the lock) is never touched."""
    removed = []
    for p in Path(run_dir).rglob(".*.tmp-*"):
        m = _TEMP.match(p.name)
        if not (p.is_file() and m and m["name"] in TEMP_OWNERS) or psutil.pid_exists(int(m["pid"])):
            continue
        p.unlink(missing_ok=True)
        removed.append(p)
    if removed:
        print(
            f"[run] removed {len(removed)} temporary file(s) left by a killed writer: "
            + ", ".join(str(p.relative_to(run_dir)) for p in removed)
        )
    return removed


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    if isinstance(a, list | tuple) and isinstance(b, list | tuple):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    return a == b


def config_differences(
    saved: Mapping[str, Any], new: Mapping[str, Any], ignore: Iterable[str] = NEVER_COMPARED
) -> dict[str, tuple[Any, Any]]:
    """``{field: (saved value, new value)}`` for every field that differs (missing on one side included)."""
    skip = set(ignore)
    out = {}
    for k in sorted(set(saved) | set(new)):
        if k in skip or k.rsplit(".", 1)[-1] in skip:
            continue
        a, b = saved.get(k, "<absent>"), new.get(k, "<absent>")
        if not _same(a, b):
            out[k] = (a, b)
    return out


def check_resume(
    saved: Mapping[str, Any], new: Mapping[str, Any], overridable: Iterable[str], overrides: Iterable[str]
) -> dict[str, tuple[Any, Any]]:
    """Refuse a resume whose settings differ from the checkpoint's; return the allowed (overridden) changes.

    A difference is allowed only when its field is in ``overridable`` (fields that cannot change what the run
    computes, or whose change is well defined, e.g. the total number of steps) *and* named in ``overrides``.
    """
    overridable, overrides = set(overridable), set(overrides)
    bad = overrides - overridable
    if bad:
        raise RunDirError(
            f"--run.resume_override {' '.join(sorted(bad))}: not overridable on resume; the fields that "
            f"are: {', '.join(sorted(overridable))}"
        )
    diff = config_differences(saved, new)
    refused = {k: v for k, v in diff.items() if k not in overrides}
    if refused:
        lines = "\n".join(f"  {k}: {a!r} (checkpoint) -> {b!r} (now)" for k, (a, b) in refused.items())
        hint = sorted(set(refused) & overridable)
        raise RunDirError(
            "--run.resume refused: these settings differ from the checkpoint's, and a resumed run must continue the "
            f"same training:\n{lines}\nRerun with the checkpoint's settings (they are in its config.json), or "
            "start a new run with another --run.exp_name."
            + (f" To change {', '.join(hint)} on purpose, add --run.resume_override {' '.join(hint)}." if hint else "")
        )
    return diff


def record_changes(run_dir: str | Path, at_step: int, changes: Mapping[str, tuple[Any, Any]]) -> None:
    """Append the overridden fields of a resume to ``config_changes.jsonl`` (and say so on the console)."""
    if not changes:
        return
    row = {
        "time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "step": at_step,
        "changes": {k: {"from": a, "to": b} for k, (a, b) in changes.items()},
    }
    with open(Path(run_dir) / CONFIG_CHANGES_FILE, "a") as f:
        f.write(json.dumps(row, default=str) + "\n")
    print(
        "[run] resumed with overridden settings: " + ", ".join(f"{k} {a!r} -> {b!r}" for k, (a, b) in changes.items())
    )


CHECKPOINT_DIR = "checkpoints"

LAST = "last.pt"


#: What a run writes at its top level (W&B's offline files under ``wandb/``); a fresh run starts over only these.
RUN_FILES = frozenset(
    {
        CONFIG_FILE,
        CONFIG_CHANGES_FILE,
        "metrics.jsonl",
        "machines.jsonl",
        "wandb_id",
        "wandb",
        LOCK_FILE,
        CHECKPOINT_DIR,
    }
)


#: The files a run writes through a temporary ``.NAME.tmp-PID`` beside them (its checkpoints, its exported policy,
#: its records): only temporaries of these names are ever removed as a killed writer's.
TEMP_OWNERS = frozenset(
    {*RUN_FILES, LAST, "best.pt", "model.safetensors", "config.json", "wandb_id", "metrics.jsonl", LOCK_FILE}
)
_TEMP = re.compile(r"^\.(?P<name>.+)\.tmp-(?P<pid>\d+)$")


def _stillborn(run_dir: Path, names: set[str], checkpoints: list[str]) -> bool:
    """A run of ours killed after its iteration-0 evaluation wrote ``best.pt`` and before its first ``last.pt``:
    it cannot be resumed (no state), and its ``best.pt`` holds nothing trained (the start's own weights), so a fresh
    run may start over it. Anything else in ``checkpoints/``, a ``best.pt`` of a later iteration or one that does
    not load is kept and refused."""
    if checkpoints != ["best.pt"] or "machines.jsonl" not in names:
        return False
    from dial_trl.runtime.checkpoint import CheckpointError, load_checkpoint

    try:
        return load_checkpoint(run_dir / CHECKPOINT_DIR / "best.pt").get("iteration") == 0
    except CheckpointError:
        return False


def _refuse_foreign(run_dir: Path) -> None:
    """A fresh run's directory must be new, empty, or a run of this project killed before its first checkpoint
    (:func:`_stillborn` included): never the working directory or a checkout, never one holding checkpoints or files
    no run wrote."""
    where = run_dir.resolve()
    why = protected_path(where) or (
        "it is a checkout" if (where / ".git").exists() or (where / "pyproject.toml").exists() else None
    )
    if why:
        raise RunDirError(f"--run.dir {run_dir}: {why}; give the run a directory of its own, e.g. runs/<name>")
    if not run_dir.is_dir():
        return
    names = {p.name for p in run_dir.iterdir() if not (p.name.startswith(".") and ".tmp-" in p.name)}
    checkpoints = (
        sorted(p.name for p in (run_dir / CHECKPOINT_DIR).iterdir()) if (run_dir / CHECKPOINT_DIR).is_dir() else []
    )
    foreign = sorted(names - RUN_FILES)
    if checkpoints and not _stillborn(run_dir, names, checkpoints):
        foreign = [f"{CHECKPOINT_DIR}/{n}" for n in checkpoints] + foreign
    elif names & {CONFIG_FILE, "metrics.jsonl"} and "machines.jsonl" not in names:
        foreign = sorted(names & {CONFIG_FILE, "metrics.jsonl"}) + foreign  # no run of ours wrote them
    if foreign:
        raise RunDirError(
            f"{run_dir} holds files this new run did not write ({', '.join(foreign[:6])}"
            f"{', …' if len(foreign) > 6 else ''}); a fresh run never writes over them: choose a new --run.dir "
            "(or --run.exp_name), or --run.resume true to continue the run that is there"
        )


def prepare_run_dir(run_dir: str | Path, resume: bool) -> tuple[Path, RunDirLock]:
    """Check ``run_dir`` against ``resume`` and take its lock; nothing else is written yet.

    Refuses to start a new run where checkpoints exist, and to resume where none does. Returns the directory and
    the held :class:`~dial_trl.runtime.run_dir.RunDirLock` (released at exit). Call :func:`record_machine` once the
    resume has been validated.
    """
    run_dir = Path(run_dir)
    last = run_dir / CHECKPOINT_DIR / LAST
    if resume and not last.exists():
        raise RunDirError(f"--run.resume: no checkpoint at {last}")
    if not resume and last.exists():
        raise RunDirError(
            f"{run_dir} already holds a run ({last}); pass --run.resume true to continue it, or choose "
            "another --run.exp_name / --run.dir"
        )
    if not resume:
        _refuse_foreign(run_dir)
    lock = RunDirLock(run_dir).acquire()
    if not resume and last.exists():  # another process finished a first checkpoint while we waited for nothing
        lock.release()
        raise RunDirError(f"{run_dir} already holds a run ({last})")
    (run_dir / CHECKPOINT_DIR).mkdir(parents=True, exist_ok=True)
    return run_dir, lock
