"""Run recipes as their own processes, reusing a finished run and resuming an interrupted one (drivers such as
``recipes/report.py`` and ``recipes/main_job.py`` build on it).

A run is reused or resumed only if it was trained on the data now at ``data`` (same content hash): runs made from
an older or different build are never mixed into a report. A finished run is reused only with the settings asked
for now (:func:`settings_check`; an unfinished one is checked by its recipe on resume): a report whose arguments
changed never shows old runs under its new commands.

:func:`run_recipes` runs trainings side by side (``jobs`` at a time). Each then gets ``cpus // jobs`` torch
threads (``--run.threads``, unless its arguments set it) so that the processes never oversubscribe the cores, and
writes its output to a log file instead of the terminal. A run may name the runs it needs finished first
(``RecipeRun.after``: a GRPO run its SFT run); a free slot goes to the first run that is ready, so one driver
call can queue both stages without a core idling at the stage boundary. On the project's 2-core machines two
1-thread trainings side by side make about twice the progress of one 2-thread training (``reports/perf.md``); a
1-thread run is not bit-identical to a 2-thread one (other reduction order in the matmuls), so ``jobs`` is part
of what a report records.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import json
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from tqdm import tqdm

from dial_trl.files import file_sha256
from dial_trl.reproduce.launchers import (  # noqa: F401 - available_cpus, threads_per_job: re-exported
    Launcher,
    LocalLauncher,
    RecipeCommand,
    available_cpus,
    threads_per_job,
)
from dial_trl.runtime.checkpoint import load_checkpoint
from dial_trl.runtime.config import flat_config, saved_config
from dial_trl.runtime.run_dir import CHECKPOINT_DIR, LAST, config_differences

RECIPES_DIR = Path(__file__).resolve().parents[2] / "recipes"
THREADS_FLAG = "--run.threads"


def dataset_hash(data: str | Path) -> str | None:
    """The content hash in ``<data>/benchmark.json`` (None when there is none)."""
    meta = Path(data) / "benchmark.json"
    return json.loads(meta.read_text()).get("content_hash") if meta.exists() else None


#: ``differs(payload)`` → ``{field: (the checkpoint's value, the value asked for)}``; empty when they agree.
Differs = Callable[[dict[str, Any]], dict[str, tuple[Any, Any]]]


def settings_check(cls: type, requested: Any, may_differ: Sequence[str] = ()) -> Differs:
    """A :data:`Differs` for runs of the recipe config ``cls``: the checkpoint's config (read as a resume reads it:
    :func:`~dial_trl.runtime.config.saved_config`) against ``requested``, except the dotted fields in ``may_differ``
    (e.g. a recipe's resume-overridable ones: the run length, which ``done`` judges, and the run options)."""
    wanted, skip = flat_config(requested), set(may_differ)

    def differs(payload: dict[str, Any]) -> dict[str, tuple[Any, Any]]:
        saved = flat_config(saved_config(cls, payload.get("config", {})))
        return {k: v for k, v in config_differences(saved, wanted).items() if k not in skip}

    return differs


def run_recipe(
    script: str,
    run_dir: Path,
    args: Sequence[str],
    *,
    done: Callable[[dict[str, Any]], bool],
    data: str | Path,
    recipes_dir: Path = RECIPES_DIR,
    log: Path | None = None,
    differs: Differs | None = None,
    parent: Path | None = None,
    launcher: Launcher | None = None,
) -> float:
    """Run ``recipes/<script>`` into ``run_dir`` (on ``launcher``: this machine by default) unless its last
    checkpoint says it is ``done``; resume it if it was interrupted. Returns the seconds spent (0.0 when reused).
    Raises ``SystemExit`` with the way forward when the run was trained on other data than ``data`` holds now,
    when it started from another checkpoint than ``parent`` holds now (its ``sft_sha256``: an SFT model retrained
    at the same path), or when it is done but ``differs`` finds settings other than those asked for. With ``log``,
    the process's stdout and stderr are appended to that file (a resumed run's segments follow one another)
    instead of going to this terminal; a failure then raises ``RuntimeError`` naming the log and quoting its end.
    The checks above run here, before anything is launched; the command (resume or not) is resolved where the run
    starts (:class:`~dial_trl.reproduce.launchers.RecipeCommand`)."""
    last = run_dir / CHECKPOINT_DIR / LAST
    if last.exists():
        payload = load_checkpoint(last)
        current = dataset_hash(data)
        if payload.get("dataset_hash") != current:
            raise SystemExit(
                f"[report] {run_dir} was trained on other data (content hash "
                f"{payload.get('dataset_hash')}) than {data} holds now ({current}): move {run_dir} "
                "away to retrain it, or use another --run_prefix"
            )
        if parent is not None:  # a GRPO run belongs to the SFT checkpoint it started from, not to its path
            recorded, now = payload.get("sft_sha256"), file_sha256(parent) if Path(parent).is_file() else None
            if recorded != now:
                raise SystemExit(
                    f"[report] {run_dir} started from another SFT checkpoint (sha256 "
                    f"{(recorded or 'not recorded')[:12]}) than {parent} holds now "
                    f"({(now or 'no file')[:12]}): it was retrained or replaced since; move {run_dir} away to "
                    "retrain it from the new one, or use another --run_prefix"
                )
        if done(payload):
            diff = differs(payload) if differs is not None else {}
            if diff:
                lines = "\n".join(f"  {k}: {a!r} (the run) -> {b!r} (asked for now)" for k, (a, b) in diff.items())
                raise SystemExit(
                    f"[report] {run_dir} is finished, but with other settings than asked for now:\n{lines}\n"
                    f"Move {run_dir} away to retrain it, or use another --run_prefix."
                )
            print(f"[report] reusing finished run {run_dir}")
            return 0.0
    command = RecipeCommand(script, run_dir, tuple(args), recipes_dir)
    print(f"[report] $ {command.shown()}" + (f"  (output: {log})" if log is not None else ""), flush=True)
    t0 = time.perf_counter()
    (launcher or LocalLauncher()).run(command, log)
    return time.perf_counter() - t0


@dataclasses.dataclass(frozen=True)
class RecipeRun:
    """One training a driver needs: ``recipes/<script> <args> --run.dir <run_dir>``, finished once ``done`` holds
    for its last checkpoint's payload (e.g. ``lambda p: p["step"] >= 2000``); with ``differs``
    (:func:`settings_check`), a finished run is reused only if it finds no difference. ``after`` names the runs
    (their :attr:`name`) that must have finished before this one starts, e.g. the SFT run a GRPO run starts from;
    ``parent`` the checkpoint file it starts from, whose hash a reused or resumed run must have recorded."""

    script: str
    run_dir: Path
    args: tuple[str, ...]
    done: Callable[[dict[str, Any]], bool]
    differs: Differs | None = None
    after: tuple[str, ...] = ()
    parent: Path | None = None  # the checkpoint it starts from (a GRPO run's SFT checkpoint; run_recipe)

    @property
    def name(self) -> str:
        return f"{self.run_dir.parent.name}/{self.run_dir.name}"


def run_recipes(
    runs: Sequence[RecipeRun],
    *,
    data: str | Path,
    jobs: int = 1,
    log_dir: Path | None = None,
    recipes_dir: Path = RECIPES_DIR,
    launcher: Launcher | None = None,
) -> dict[str, float]:
    """Run every one of ``runs`` (see :func:`run_recipe`), ``jobs`` at a time; returns seconds per run name.

    ``launcher`` (:mod:`dial_trl.reproduce.launchers`) says where they run: by default this machine
    (``LocalLauncher(jobs)``); a ``SubmititLauncher`` makes each run a cluster job, as many in flight as its
    ``parallel``, each with its ``threads()``, its output in ``log_dir`` as below (a shared path), and a progress
    bar over the jobs (done of all, running, failed).

    ``jobs = 1`` runs them one after another in this terminal, exactly as :func:`run_recipe` does. With
    ``jobs > 1`` they run side by side, each with :func:`threads_per_job` torch threads (unless its arguments
    set ``--run.threads``) and its output in ``<log_dir>/<group>-<run>.log``; a line is printed as each starts
    and ends. A run waits for the runs its ``after`` names; whenever a slot frees, the first run in list order
    whose prerequisites have all finished starts (so a run that is ready never waits behind one that is not).
    Prerequisites must be listed before the runs that need them (``ValueError`` otherwise). When one fails, no
    further run is started, the ones in flight finish (they are resumable anyway), and ``SystemExit`` lists every
    failure with the end of its log.
    """
    check_order(runs)
    launcher = launcher or LocalLauncher(jobs)
    jobs, threads = launcher.parallel, launcher.threads()
    if jobs == 1 and isinstance(launcher, LocalLauncher):
        return {
            r.name: run_recipe(
                r.script,
                r.run_dir,
                r.args,
                done=r.done,
                data=data,
                recipes_dir=recipes_dir,
                differs=r.differs,
                parent=r.parent,
            )
            for r in runs
        }
    if log_dir is None:
        raise ValueError(
            f"run_recipes with jobs > 1 or the {launcher.name} launcher needs a log_dir for the runs' output"
        )
    failures, seconds = {}, {}

    def one(r: RecipeRun) -> None:
        args = list(r.args) if THREADS_FLAG in r.args else [*r.args, THREADS_FLAG, str(threads)]
        log = log_dir / f"{r.name.replace('/', '-')}.log"
        try:
            seconds[r.name] = run_recipe(
                r.script,
                r.run_dir,
                args,
                done=r.done,
                data=data,
                recipes_dir=recipes_dir,
                log=log,
                differs=r.differs,
                parent=r.parent,
                launcher=launcher,
            )
            if seconds[r.name]:
                print(f"[report] finished {r.name} in {seconds[r.name]:.0f} s", flush=True)
        except (RuntimeError, SystemExit) as err:
            failures[r.name] = str(err)

    schedule(runs, one, jobs=jobs, finished=seconds, failures=failures, desc=f"jobs ({launcher.name})")
    if failures:
        raise SystemExit("[report] trainings failed:\n" + "\n".join(f"- {k}: {v}" for k, v in failures.items()))
    return seconds


def schedule(
    runs: Sequence[RecipeRun],
    start: Callable[[RecipeRun], None],
    *,
    jobs: int,
    finished: Mapping[str, Any],
    failures: Mapping[str, str],
    desc: str,
) -> None:
    """Call ``start(run)`` for every one of ``runs``, ``jobs`` at a time on threads, with a progress bar: whenever a
    slot frees, the first run in list order whose ``after`` runs are all in ``finished`` starts. ``start`` records a
    run's result in ``finished`` or its failure in ``failures`` (and raises nothing); after a failure no further
    run starts and the ones in flight finish."""
    pending, in_flight = list(runs), {}
    bar = tqdm(total=len(runs), desc=desc, unit="job", dynamic_ncols=True, leave=True)
    with bar, concurrent.futures.ThreadPoolExecutor(max_workers=jobs) as pool:
        while pending or in_flight:
            while not failures and len(in_flight) < jobs:
                ready = next((r for r in pending if all(name in finished for name in r.after)), None)
                if ready is None:
                    break
                pending.remove(ready)
                in_flight[pool.submit(start, ready)] = ready
            if not in_flight:
                break  # a failure stopped new starts (listed order guarantees progress otherwise)
            done, _ = concurrent.futures.wait(in_flight, return_when=concurrent.futures.FIRST_COMPLETED)
            for future in done:
                del in_flight[future]
                future.result()  # `start` catches a run's failure; anything else is a bug and surfaces here
                bar.update(1)
            bar.set_postfix(running=len(in_flight), failed=len(failures), refresh=True)


def check_order(runs: Sequence[RecipeRun]) -> None:
    """Raise ``ValueError`` unless every name in a run's ``after`` is a run listed before it (names are unique)."""
    seen: set[str] = set()
    for r in runs:
        if r.name in seen:
            raise ValueError(f"two runs are named {r.name!r}")
        for need in r.after:
            if need not in seen:
                where = "listed after it" if any(o.name == need for o in runs) else "not among the runs"
                raise ValueError(f"{r.name} runs after {need}, which is {where}")
        seen.add(r.name)
