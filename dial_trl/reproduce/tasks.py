"""The report's cached evaluations as plain task records, and a pool of worker processes that fills the cache.

Each :class:`EvalTask` is one evaluation of one checkpoint on the held-out pool — the scores of N proposals of a
strategy (DIAL Figure 3), the diversity metrics (Table 3) or the intent adherence — and names its
:class:`~dial_trl.reproduce.cache.EvalCache` entry. The evaluations are independent, deterministic (seeded
generators, zero-noise ODE decodes) and dominated by small matmuls that a second intra-op thread barely speeds up
(``reports/perf.md``), so :func:`warm_cache` runs the missing ones side by side in ``jobs`` spawned processes with
``cpus // jobs`` torch threads each; the caller then reads every result back from the cache exactly as if it had
computed it in turn. ``jobs = 1`` computes nothing ahead: the caller's sequential pass does the work in its own
process, as it always did. Results from workers with fewer threads equal the sequential ones to float round-off
(a matmul's reduction order depends on its thread count), not bit for bit.
"""

from __future__ import annotations

import dataclasses
import multiprocessing as mp
import time
from collections.abc import Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict
from tqdm import tqdm

from dial_trl.evaluation.adherence import intent_adherence
from dial_trl.evaluation.diversity import PROPOSAL_STRATEGIES, diversity_metrics, score_proposals, strategy_proposals
from dial_trl.files import publish_directory
from dial_trl.policy.model import FlowPolicy
from dial_trl.reproduce.cache import EvalCache
from dial_trl.reproduce.orchestration import threads_per_job
from dial_trl.runtime.policy_io import policy_from_checkpoint
from dial_trl.runtime.threads import configure_threads

#: What a task may evaluate (its cache entry's name).
TASK_KINDS = (
    *(f"proposals-{s}" for s in PROPOSAL_STRATEGIES),
    "diversity",
    "diversity-null",
    "adherence",
    "adherence-adaptive",
)


@dataclasses.dataclass(frozen=True)
class EvalTask:
    """One evaluation of ``ckpt``: ``what`` (one of :data:`TASK_KINDS`) under ``settings`` (the cache key's
    settings; ``num_steps`` — the ODE steps — is read from them, and ``n`` — proposals per scene — for the
    ``proposals-*`` kinds; ``cfg_weight`` and ``cfg_slope`` for ``adherence-adaptive``, the feasible intents'
    adherence under the intent-adaptive CFG weight, :mod:`dial_trl.policy.guidance`)."""

    what: str
    ckpt: Path
    settings: Mapping[str, Any]

    def __post_init__(self) -> None:
        if self.what not in TASK_KINDS:
            raise ValueError(f"an evaluation task is one of {TASK_KINDS}, got {self.what!r}")
        need = ("num_steps", "n") if self.what.startswith("proposals-") else ("num_steps",)
        if self.what == "adherence-adaptive":
            need = ("num_steps", "cfg_weight", "cfg_slope")
        missing = [k for k in need if k not in self.settings]
        if missing:
            raise ValueError(f"{self.what} needs {missing} in its settings")

    def compute(self, model: FlowPolicy, pool: TensorDict) -> Any:
        """The value the cache stores: scores [F, N] (proposals), a dict of floats (diversity) or
        ``{weight: Adherence state}`` (adherence)."""
        steps = self.settings["num_steps"]
        if self.what.startswith("proposals-"):
            strategy = self.what.removeprefix("proposals-")
            n = self.settings["n"]
            return score_proposals(pool, strategy_proposals(model, pool, strategy, n, num_steps=steps))
        if self.what == "adherence":
            return {w: a.to_state() for w, a in intent_adherence(model, pool, num_steps=steps).items()}
        if self.what == "adherence-adaptive":
            w, slope = float(self.settings["cfg_weight"]), float(self.settings["cfg_slope"])
            res = intent_adherence(model, pool, cfg_weights=(w,), cfg_slope=slope, num_steps=steps, all_intents=False)
            return res[w].to_state()
        return diversity_metrics(model, pool, steps, unconditional=self.what == "diversity-null")

    def get(self, cache: EvalCache, model: FlowPolicy | None, pool: TensorDict) -> Any:
        """The cached value, computed (with ``model``, or the checkpoint's policy when None) if missing."""

        def compute() -> Any:
            return self.compute(model if model is not None else policy_from_checkpoint(self.ckpt)[0], pool)

        return cache.get(self.what, [self.ckpt], self.settings, compute)


_WORKER: dict[str, Any] = {}


def _init_worker(root: str, pool: TensorDict, threads: int) -> None:
    configure_threads(threads)
    _WORKER.update(cache=EvalCache(root), pool=pool)


def _run_task(task: EvalTask) -> None:
    task.get(_WORKER["cache"], None, _WORKER["pool"])  # stored in the cache; the caller reads it back


class EvalJob:
    """One evaluation as a cluster job (:meth:`~dial_trl.reproduce.launchers.SubmititLauncher.map_groups`): reads
    the pool from the memory-mapped copy :func:`warm_cache` wrote beside the cache (plain tensor files, no pickle),
    computes ``task`` with ``threads`` torch threads and stores it in the cache at ``root``, which the report reads
    back. Cache, pool copy and checkpoints must lie on a path the job's node shares."""

    def __init__(self, root: str | Path, pool_dir: str | Path, threads: int) -> None:
        self.root, self.pool_dir, self.threads = str(root), str(pool_dir), threads

    def __call__(self, task: EvalTask) -> str:
        configure_threads(self.threads)
        task.get(EvalCache(self.root), None, TensorDict.load_memmap(self.pool_dir))
        return task.what


def shared_pool(pool: TensorDict, cache: EvalCache) -> Path:
    """``pool`` memory-mapped under the cache's ``pools/`` folder, named by its content (written once, atomically:
    a concurrent writer of the same pool leaves one copy)."""
    import hashlib

    digest = hashlib.sha256()
    for key in sorted(pool.keys(include_nested=True, leaves_only=True), key=str):
        value = pool.get(key).contiguous().cpu()
        digest.update(f"{key}:{value.dtype}:{tuple(value.shape)}".encode())
        digest.update(value.view(-1).view(torch.uint8).numpy().tobytes() if value.numel() else b"")
    target = Path(cache.root) / "pools" / digest.hexdigest()[:16]
    return publish_directory(target, lambda tmp: pool.cpu().memmap(tmp), done="meta.json")


def warm_cache(
    tasks: Sequence[EvalTask],
    cache: EvalCache,
    pool: TensorDict,
    *,
    jobs: int,
    threads: int | None = None,
    launcher: Any = None,
) -> dict[str, Any]:
    """Compute the tasks of ``tasks`` that ``cache`` lacks in ``jobs`` worker processes (``threads`` torch threads
    each; default: the available CPUs shared out), each storing its result in the cache. ``jobs = 1`` does nothing
    (the caller computes in turn). Tasks run in the given order as workers free up — put the long ones first.

    ``launcher``: a :class:`~dial_trl.reproduce.launchers.SubmititLauncher` makes each missing evaluation a cluster
    job of its own instead (:class:`EvalJob`; ``jobs`` is then ignored, the launcher's CPUs per job are the
    threads), with a progress bar over the jobs; a failed job is submitted again as the launcher's trainings are.

    Returns ``{"computed": [what of each task run], "seconds": wall time, "jobs": jobs}``. A failing task stops
    the pool (the ones already stored stay cached) and its error is raised here.
    """
    unique = {cache.key(t.what, [t.ckpt], t.settings)[1]: t for t in tasks}  # one run per cache entry
    todo = [t for t in unique.values() if not cache.has(t.what, [t.ckpt], t.settings)]
    if launcher is not None and hasattr(launcher, "map_groups") and todo:
        t0 = time.perf_counter()
        job = EvalJob(cache.root, shared_pool(pool, cache), threads or launcher.threads())
        launcher.map_groups(job, todo, name="evaluations", desc=f"evaluations ({launcher.name} jobs)")
        return {"computed": [t.what for t in todo], "seconds": time.perf_counter() - t0, "jobs": len(todo)}
    if jobs <= 1 or not todo:
        return {"computed": [], "seconds": 0.0, "jobs": jobs}
    threads = threads if threads is not None else threads_per_job(jobs)
    t0 = time.perf_counter()
    # spawn, not fork: this process may have torch threads running
    context = mp.get_context("spawn")
    init = (str(cache.root), pool, threads)
    desc = f"evaluations ({jobs} workers x {threads} thread{'s' if threads > 1 else ''})"
    with ProcessPoolExecutor(min(jobs, len(todo)), mp_context=context, initializer=_init_worker, initargs=init) as ex:
        futures = {ex.submit(_run_task, t): t for t in todo}
        with tqdm(total=len(todo), desc=desc, unit="eval") as bar:
            pending = set(futures)
            while pending:
                # FIRST_COMPLETED, not FIRST_EXCEPTION: the latter returns only when every task is done (or one
                # failed), so the bar would sit at 0 until the end
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                bar.update(len(done))
                failed = [f for f in done if f.exception() is not None]
                if failed:
                    for f in pending:
                        f.cancel()
                    task = futures[failed[0]]
                    raise RuntimeError(
                        f"evaluation {task.what} of {task.ckpt} failed in a worker: {failed[0].exception()!r}"
                    ) from failed[0].exception()
    return {"computed": [t.what for t in todo], "seconds": time.perf_counter() - t0, "jobs": jobs}
