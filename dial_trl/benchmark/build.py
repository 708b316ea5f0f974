"""Build the embedded benchmark as two LeRobot datasets: ``train`` (SFT demonstrations) and ``rfs_pool``.

Layout of a build directory ``DIR``::

    DIR/benchmark.json      build config, content hash, sequence table, measured properties
    DIR/README.md           dataset card (features, units, counts, scenario mix, rater rules, properties)
    DIR/train/              LeRobotDataset: every frame of the training sequences (one episode per sequence)
    DIR/rfs_pool/           LeRobotDataset: one rater-labelled frame per pool sequence

A build is deterministic for its config (the seed included), runs sequences in worker processes with a progress bar,
writes into a temporary sibling directory and renames it into place only when complete, so an interrupted build
leaves nothing that :func:`dial_trl.data.load_benchmark` would accept (and the next build removes what a killed one
left). The content hash covers the config, :data:`BENCHMARK_VERSION` and the simulator version, and the content is
the same for any number of workers; ``benchmark.json`` records the sha256 of every data file, so a damaged build is
rebuilt rather than reused. Deterministic means every table and statistic, not every byte: two builds of one config
differ in the parquet files' metadata (HF ``datasets`` stores a random ``fingerprint`` there) and in the key order
of ``meta/stats.json`` (LeRobot aggregates over a set of feature names), so the manifest checks a build's own
integrity, not that two builds are the same — compare the tables for that. An existing directory with another hash
is never reused or overwritten silently, and ``overwrite`` never replaces anything that is not one of our builds.
Processes that build one directory at the same time take turns on a lock file beside it (``.NAME.lock``, removed
when the build ends, however it ends): one builds, the rest reuse its build.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import multiprocessing as mp
import os
import shutil
import time
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from dial_trl import keys
from dial_trl.benchmark.bev import BEV_SIZE
from dial_trl.benchmark.card import write_card
from dial_trl.benchmark.episodes import SequenceData, SequenceTask, make_sequence
from dial_trl.benchmark.properties import measure_properties
from dial_trl.benchmark.scenarios import ROUTINE_WEIGHTS, SCENARIOS
from dial_trl.data import (
    COUNTERFACTUAL_DIR,
    LAYOUT_VERSION,
    META_FILE,
    POOL_DIR,
    SEQUENCES_FILE,
    TRAIN_DIR,
    features,
    file_manifest,
    lerobot_writer,
)
from dial_trl.files import is_disk_full, protected_path

BENCHMARK_VERSION = 3  # bump when simulation, frames or rater rules change (3: episodes independent of process history)
FPS = 2  # the default build: one frame every 0.5 s (a build's own rate is BuildConfig.fps)
TASK = "drive"


@dataclass
class BuildConfig:
    """What a build makes. Presets: :data:`PRESETS`."""

    num_train_sequences: int = 300
    num_pool_sequences: int = 438  # DIAL §4.1: the RFS-labelled validation pool has 438 sequences
    frame_every_s: float = 0.5
    seed: int = 0
    scenario_weights: dict[str, float] = field(default_factory=lambda: dict(ROUTINE_WEIGHTS))
    #: The RFS pool's own scenario mix (None: the same as training). The long-tail presets draw the pool mostly
    #: from rare events, as DIAL's RL pool is WOD-E2E's hard validation set, and train on mostly routine driving.
    pool_scenario_weights: dict[str, float] | None = None
    #: Counterfactual demonstrations (not in DIAL): for every training frame, the best rater candidate of each other
    #: feasible intent (scored by the rater rule, at least ``counterfactual_min_score``) becomes one more
    #: demonstration of that intent from the same state, written to the ``train_counterfactual`` split. Off by
    #: default: real WOD-E2E has one demonstration per scene, and both settings stay measurable.
    counterfactuals: bool = False
    counterfactual_min_score: float = 7.0
    #: Pool sequences set aside as a test split (not in DIAL; :func:`dial_trl.splits.split_pool`): ranked by the
    #: same hash after the held-out ones, which then serve as the selection split. 0: DIAL's two splits.
    pool_test_sequences: int = 0

    @property
    def fps(self) -> int:
        """LeRobot frame rate of the build: one frame every ``frame_every_s`` (so timestamps and
        ``delta_timestamps`` mean seconds)."""
        fps = 1.0 / self.frame_every_s
        if abs(fps - round(fps)) > 1e-9 or round(fps) < 1:
            raise ValueError(f"frame_every_s {self.frame_every_s} must be 1/n seconds for an integer frame rate")
        return int(round(fps))

    def content_hash(self) -> str:
        """Hash of everything the data depends on: this config, :data:`BENCHMARK_VERSION` (our simulation,
        frame and rater code) and the simulator's version (releases in :data:`SIMULATOR_EQUIVALENT` as the one they
        equal). Worker count and machine never change the data."""
        from importlib.metadata import version

        fields = asdict(self)
        if not self.counterfactuals:  # builds without them hash as before the option existed
            del fields["counterfactuals"], fields["counterfactual_min_score"]
        if self.pool_scenario_weights is None:  # likewise
            del fields["pool_scenario_weights"]
        if not self.pool_test_sequences:  # likewise
            del fields["pool_test_sequences"]
        weights = {**self.scenario_weights, **(self.pool_scenario_weights or {})}
        if any(w > 0 and SCENARIOS[n].event is not None for n, w in weights.items()):  # the rare-event code too
            from dial_trl.benchmark.events import EVENTS_VERSION

            fields["events_version"] = EVENTS_VERSION
        simulator = version("highway-env")
        blob = json.dumps(
            {"version": BENCHMARK_VERSION, "highway_env": SIMULATOR_EQUIVALENT.get(simulator, simulator), **fields},
            sort_keys=True,
        )
        return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _mix(routine_share: float) -> dict[str, float]:
    """Scenario weights with ``routine_share`` of the mass on the routine scenarios (in their default proportions)
    and the rest split equally over the rare events."""
    total = sum(ROUTINE_WEIGHTS.values())
    events = [n for n, s in SCENARIOS.items() if s.event is not None]
    return {
        **{n: routine_share * w / total for n, w in ROUTINE_WEIGHTS.items()},
        **{n: (1.0 - routine_share) / len(events) for n in events},
    }


LONGTAIL_TRAIN_WEIGHTS = _mix(0.85)
LONGTAIL_POOL_WEIGHTS = _mix(0.20)

PRESETS: dict[str, BuildConfig] = {
    "default": BuildConfig(),
    "smoke": BuildConfig(num_train_sequences=6, num_pool_sequences=12, frame_every_s=1.0),
    # the same scenes (same pool, same training sequences) with counterfactual demonstrations added
    "default-cf": BuildConfig(counterfactuals=True),
    "smoke-cf": BuildConfig(num_train_sequences=6, num_pool_sequences=12, frame_every_s=1.0, counterfactuals=True),
    # Long tail (not in DIAL; dial_trl.benchmark.events): training mostly routine with 15% rare events, the pool
    # 80% rare events.
    "longtail": BuildConfig(scenario_weights=LONGTAIL_TRAIN_WEIGHTS, pool_scenario_weights=LONGTAIL_POOL_WEIGHTS),
    "smoke-longtail": BuildConfig(
        num_train_sequences=6,
        num_pool_sequences=12,
        frame_every_s=1.0,
        scenario_weights=LONGTAIL_TRAIN_WEIGHTS,
        pool_scenario_weights=LONGTAIL_POOL_WEIGHTS,
    ),
    # Long tail with three disjoint pool splits (not in DIAL; the plan in
    # reports/notes/2026-12-24-decisive-experiment-plan.md): the same mixes as ``longtail``, new scenes (seed 1),
    # 1400 pool sequences split by hash into 100 selection (held-out), 300 test and 1000 RL-train.
    "longtail-3split": BuildConfig(
        num_pool_sequences=1400,
        seed=1,
        scenario_weights=LONGTAIL_TRAIN_WEIGHTS,
        pool_scenario_weights=LONGTAIL_POOL_WEIGHTS,
        pool_test_sequences=300,
    ),
    "smoke-longtail-3split": BuildConfig(
        num_train_sequences=6,
        num_pool_sequences=12,
        frame_every_s=1.0,
        seed=1,
        scenario_weights=LONGTAIL_TRAIN_WEIGHTS,
        pool_scenario_weights=LONGTAIL_POOL_WEIGHTS,
        pool_test_sequences=3,
    ),
}


#: highway-env releases found to simulate exactly as an earlier release (-> that release): built with both, the
#: ``default`` and ``longtail`` presets gave identical frame tables, sequence tables and measured properties
#: (2026-12-24, CHANGELOG). They hash as that release, so a content hash names the data, not which of two equivalent
#: simulators made it; any other release hashes as itself, and a build is redone.
SIMULATOR_EQUIVALENT: dict[str, str] = {"1.12.2": "1.12.1"}

#: Benchmark designs frozen before the first GRPO run on them (preset -> content hash): DIAL's comparisons are read
#: on these builds, so a design is never changed after a GRPO result on it was seen — a new design is a new preset.
#: ``longtail``: frozen 2026-12-22 with the premise measured in reports/notes/2026-12-20-longtail-premise.md.
#: ``longtail-3split``: frozen 2026-12-24, after its build and before any training on it
#: (reports/notes/2026-12-24-decisive-experiment-plan.md).
FROZEN_DESIGNS: dict[str, str] = {"longtail": "cd1351a48ab0fc5c", "longtail-3split": "d8600322442d40ba"}


def make_tasks(config: BuildConfig) -> tuple[list[SequenceTask], list[SequenceTask]]:
    """Deterministic scenario and seed per sequence; train and pool seeds never collide."""
    rng = np.random.default_rng(config.seed)
    out = []
    for split, count, tag, offset in (
        ("train", config.num_train_sequences, "t", 0),
        ("pool", config.num_pool_sequences, "v", 5_000_000),
    ):
        weights = config.pool_scenario_weights if split == "pool" and config.pool_scenario_weights else None
        weights = weights or config.scenario_weights
        names = sorted(weights)
        w = np.array([weights[n] for n in names], dtype=float)
        picks = rng.choice(len(names), size=count, p=w / w.sum())
        tasks = []
        for i, k in enumerate(picks):
            sc = SCENARIOS[names[k]]
            tasks.append(
                SequenceTask(
                    f"{sc.id_prefix}-{tag}{i:05d}",
                    sc.name,
                    config.seed * 10_000_019 + offset + i,
                    split == "pool",
                    config.frame_every_s,
                    counterfactual_min_score=config.counterfactual_min_score
                    if config.counterfactuals and split == "train"
                    else None,
                )
            )
        out.append(tasks)
    return out[0], out[1]


def _run_tasks(tasks: list[SequenceTask], workers: int, desc: str):
    from tqdm import tqdm

    if workers <= 1:
        for t in tqdm(tasks, desc=desc, unit="seq"):
            yield make_sequence(t)
        return
    # spawn, not fork: the parent has torch threads running, and fork() with live threads can deadlock.
    with mp.get_context("spawn").Pool(workers) as pool:
        yield from tqdm(pool.imap(make_sequence, tasks, chunksize=1), total=len(tasks), desc=desc, unit="seq")


def _write(root: Path, seqs: Iterable[SequenceData], labelled: bool, table: list[dict], fps: int = FPS) -> None:
    with lerobot_writer(root, features({keys.BEV: (BEV_SIZE, BEV_SIZE)}, labelled=labelled), fps) as ds:
        for ep, seq in enumerate(seqs):
            for fr in seq.frames:
                ds.add_frame({**fr, "task": TASK})
            ds.save_episode()
            table.append(
                {
                    "episode_index": ep,
                    "sequence_id": seq.task.sequence_id,
                    "scenario": seq.task.scenario,
                    "seed": seq.task.seed,
                    "num_frames": len(seq.frames),
                    "frame_times_s": seq.frame_times_s,
                    "style": seq.style,
                    **({"raters": seq.raters} if labelled else {}),
                }
            )
    (root / "meta" / SEQUENCES_FILE).write_text(
        json.dumps(
            [
                {"episode_index": r["episode_index"], "sequence_id": r["sequence_id"], "scenario": r["scenario"]}
                for r in table
            ],
            indent=0,
        )
    )


BUILD_ENTRIES = frozenset({META_FILE, "README.md", TRAIN_DIR, POOL_DIR, COUNTERFACTUAL_DIR})


class BuildError(RuntimeError):
    """A build directory cannot be written safely (not ours, a protected place, or a full disk)."""


def read_build_meta(out: Path) -> dict | None:
    """The ``benchmark.json`` of a directory that is one of our builds and holds nothing else, else None."""
    try:
        meta = json.loads((out / META_FILE).read_text())
    except (OSError, json.JSONDecodeError):
        return None
    if not isinstance(meta, dict) or "content_hash" not in meta or "benchmark_version" not in meta:
        return None
    if not {p.name for p in out.iterdir()} <= BUILD_ENTRIES:
        return None
    return meta


def build_is_intact(out: Path, meta: dict) -> bool:
    """Every file the build recorded is there with the same content (builds before the manifest: untested)."""
    files = meta.get("files")
    return files is None or file_manifest(out) == files


def remove_stale_build_dirs(out: Path) -> None:
    """Remove ``.NAME.building-PID`` siblings left by builds whose process is gone (killed with SIGKILL)."""
    for p in out.parent.glob(f".{out.name}.building-*"):
        try:
            pid = int(p.name.rsplit("-", 1)[1])
        except ValueError:
            continue
        try:
            os.kill(pid, 0)
            alive = pid != os.getpid()
        except ProcessLookupError:
            alive = False
        except PermissionError:
            alive = True
        if not alive:
            print(f"[build] removing {p}, left by a build (pid {pid}) that was killed")
            shutil.rmtree(p, ignore_errors=True)


@contextmanager
def build_lock(out: Path) -> Iterator[None]:
    """Hold an exclusive lock on ``.NAME.lock`` beside ``out`` (POSIX ``flock``; released when the process dies,
    so a killed build never leaves it held). Builders of one directory take turns: two trainings that start
    together on a missing dataset build it once, and the second reuses the first's build instead of renaming its
    own over the directory the first is already reading.

    The holder removes the lock file before it releases the lock, so nothing is left beside ``out`` (a refused
    build included). A waiter that then gets the lock on the removed file sees that the path no longer names the
    file it locked, and locks the path anew: only a lock on the file the path names counts."""
    try:
        import fcntl
    except ImportError:  # no flock (Windows): concurrent builds of one directory are the caller's to avoid
        yield
        return
    out.parent.mkdir(parents=True, exist_ok=True)
    path = out.parent / f".{out.name}.lock"
    while True:
        f = open(path, "a")  # noqa: SIM115 - held open for the lock's lifetime, closed below
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            print(f"[build] another process is building {out}; waiting for it")
            fcntl.flock(f, fcntl.LOCK_EX)
        try:
            current = os.stat(path).st_ino
        except FileNotFoundError:
            current = None
        if current == os.fstat(f.fileno()).st_ino:
            break
        f.close()  # the holder removed the file we waited on: lock the one the path names now
    try:
        yield
    finally:
        try:
            path.unlink()
        except FileNotFoundError:  # pragma: no cover - only a user removes it while we hold it
            pass
        fcntl.flock(f, fcntl.LOCK_UN)
        f.close()


def build_benchmark(out: str | Path, config: BuildConfig, workers: int | None = None, overwrite: bool = False) -> Path:
    """Build into ``out`` (see module doc) and return it.

    An intact existing build with the same content hash is reused; one that fails its file manifest is rebuilt.
    ``overwrite`` replaces only a directory that is one of our builds (its ``benchmark.json`` says so and it holds
    nothing else), never a protected place (:func:`protected_path`) or a folder with other files. The content
    does not depend on ``workers``. Concurrent calls for one ``out`` are serialised (:func:`build_lock`): the
    first builds, the others then find its build and reuse it.
    """
    out = Path(out).resolve()
    config.fps  # noqa: B018 - validates frame_every_s before any work
    with build_lock(out):
        return _build_locked(out, config, workers, overwrite)


def _build_locked(out: Path, config: BuildConfig, workers: int | None, overwrite: bool) -> Path:
    import datasets as hf_datasets

    hf_datasets.disable_progress_bars()
    digest = config.content_hash()
    remove_stale_build_dirs(out)
    if _reusable(out, digest, overwrite):
        return out
    workers = workers or max(1, min(os.cpu_count() or 1, 8))
    tmp = out.parent / f".{out.name}.building-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    try:
        _write_build(tmp, config, digest, workers)
    except BaseException as err:
        shutil.rmtree(tmp, ignore_errors=True)  # nothing half-built survives an error, Ctrl-C or a full disk
        if isinstance(err, Exception) and is_disk_full(err):
            raise BuildError(
                f"disk full while building {out} (nothing was left behind); free space on {out.parent} and rerun"
            ) from err
        raise
    if out.exists():
        shutil.rmtree(out)
    tmp.rename(out)
    return out


def _reusable(out: Path, digest: str, overwrite: bool) -> bool:
    """Whether ``out`` already holds this build intact (reused); an absent ``out``, or a damaged copy of this build,
    or another build with ``overwrite``, is rebuilt (False); anything else is a :class:`BuildError`."""
    if not out.exists():
        return False
    meta = read_build_meta(out) if out.is_dir() else None
    if meta is None:
        raise BuildError(
            f"{out} exists and is not a benchmark build (no {META_FILE} of ours, or other files "
            "in it); it is never overwritten. Choose another --out."
        )
    found = meta.get("content_hash")
    if found == digest and build_is_intact(out, meta):
        print(f"[build] {out} already holds this build (hash {digest}); reusing it")
        return True
    if found == digest:
        print(f"[build] {out} holds this build but its files are damaged or incomplete; rebuilding it")
    elif not overwrite:
        raise BuildError(
            f"{out} holds another build ({found}), not {digest}. Choose another --out, or pass "
            "--overwrite to replace that build."
        )
    why = protected_path(out)
    if why:
        raise BuildError(f"refusing to replace {out}: {why}")
    return False


def _write_build(tmp: Path, config: BuildConfig, digest: str, workers: int) -> None:
    """The build of ``config`` into the empty directory ``tmp``: the training split (and its counterfactual
    demonstrations), the rater-labelled pool, the metadata with the measured properties, the cards, the manifest."""
    t0 = time.perf_counter()
    train_tasks, pool_tasks = make_tasks(config)
    tables: dict[str, list[dict]] = {"train": [], "rfs_pool": []}
    demos: list[SequenceData] = []  # counterfactual demonstrations, written as their own split

    def keep_demos(seqs: Iterable[SequenceData]) -> Iterator[SequenceData]:
        for seq in seqs:
            if seq.counterfactual_frames:
                times = [seq.frame_times_s[d["frame"]] for d in seq.counterfactual_info]
                demos.append(
                    dataclasses.replace(
                        seq, frames=seq.counterfactual_frames, frame_times_s=times, counterfactual_frames=[]
                    )
                )
            seq.counterfactual_frames = []
            yield seq

    train_seqs = keep_demos(_run_tasks(train_tasks, workers, "train sequences"))
    _write(tmp / TRAIN_DIR, train_seqs, False, tables["train"], config.fps)
    if config.counterfactuals:
        if not demos:
            raise BuildError("no training frame had a counterfactual demonstration: lower counterfactual_min_score")
        tables[COUNTERFACTUAL_DIR] = []
        _write(tmp / COUNTERFACTUAL_DIR, demos, False, tables[COUNTERFACTUAL_DIR], config.fps)
        for row, seq in zip(tables[COUNTERFACTUAL_DIR], demos, strict=True):
            row["demonstrations"] = seq.counterfactual_info
    _write(tmp / POOL_DIR, _run_tasks(pool_tasks, workers, "rfs pool sequences"), True, tables["rfs_pool"], config.fps)
    meta = {
        "layout_version": LAYOUT_VERSION,
        "benchmark_version": BENCHMARK_VERSION,
        **({"counterfactual_dir": COUNTERFACTUAL_DIR} if config.counterfactuals else {}),
        "content_hash": digest,
        "config": asdict(config),
        "fps": config.fps,
        "sequences": tables,
        "build_seconds": None,
        "properties": None,
    }
    (tmp / META_FILE).write_text(json.dumps(meta))
    meta["properties"] = measure_properties(tmp, num_test=config.pool_test_sequences)
    meta["build_seconds"] = round(time.perf_counter() - t0, 1)
    (tmp / META_FILE).write_text(json.dumps(meta, indent=1))
    write_card(tmp, meta)  # also writes a card into each dataset directory
    meta["files"] = file_manifest(tmp)
    (tmp / META_FILE).write_text(json.dumps(meta, indent=1))
