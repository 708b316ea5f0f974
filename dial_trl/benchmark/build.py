"""Build the embedded benchmark as two LeRobot datasets: ``train`` (SFT demonstrations) and ``rfs_pool``.

Layout of a build directory ``DIR``::

    DIR/benchmark.json      build config, content hash, sequence table, measured properties
    DIR/README.md           dataset card (features, units, counts, scenario mix, rater rules, properties)
    DIR/train/              LeRobotDataset: every frame of the training sequences (one episode per sequence)
    DIR/rfs_pool/           LeRobotDataset: one rater-labelled frame per pool sequence

A build is deterministic for its config (the seed included), runs sequences in worker processes with a progress
bar, writes into a temporary sibling directory and renames it into place only when complete, so an interrupted
build leaves nothing that :func:`dial_trl.data.load_benchmark` would accept. The content hash covers the config and
:data:`BENCHMARK_VERSION`; an existing directory with another hash is never reused or overwritten silently.
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing as mp
import os
import shutil
import time
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from dial_trl import keys
from dial_trl.benchmark.episodes import SequenceData, SequenceTask, make_sequence
from dial_trl.benchmark.scenarios import SCENARIOS
from dial_trl.data import SEQUENCES_FILE, lerobot_writer

BENCHMARK_VERSION = 2  # bump when simulation, frames or rater rules change
FPS = 2  # one frame every 0.5 s
TASK = "drive"
META_FILE = "benchmark.json"
TRAIN_DIR = "train"
POOL_DIR = "rfs_pool"


@dataclass
class BuildConfig:
    """What a build makes. Presets: :data:`PRESETS`."""

    num_train_sequences: int = 300
    num_pool_sequences: int = 438  # DIAL §4.1: the RFS-labelled validation pool has 438 sequences
    frame_every_s: float = 0.5
    seed: int = 0
    scenario_weights: dict[str, float] = field(
        default_factory=lambda: {name: s.weight for name, s in SCENARIOS.items()})

    def content_hash(self) -> str:
        blob = json.dumps({"version": BENCHMARK_VERSION, **asdict(self)}, sort_keys=True)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]


PRESETS: dict[str, BuildConfig] = {
    "default": BuildConfig(),
    "smoke": BuildConfig(num_train_sequences=6, num_pool_sequences=12, frame_every_s=1.0),
}


def features(labelled: bool) -> dict[str, dict]:
    """LeRobot feature specs of the frame schema (:mod:`dial_trl.keys`)."""
    f = {
        keys.STATE: {"dtype": "float32", "shape": (keys.PAST_STEPS, keys.STATE_DIM), "names": None},
        keys.INIT_SPEED: {"dtype": "float32", "shape": (1,), "names": None},
        keys.ROUTE: {"dtype": "int64", "shape": (1,), "names": None},
        keys.BEV: {"dtype": "image", "shape": (64, 64, 3), "names": ["height", "width", "channels"]},
        keys.ACTION: {"dtype": "float32", "shape": (keys.FUTURE_STEPS, keys.WAYPOINT_DIM), "names": None},
        keys.INTENT: {"dtype": "int64", "shape": (1,), "names": None},
    }
    if labelled:
        f[keys.RATER_TRAJECTORIES] = {"dtype": "float32", "shape": (keys.NUM_RATERS, keys.FUTURE_STEPS, 2),
                                      "names": None}
        f[keys.RATER_SCORES] = {"dtype": "float32", "shape": (keys.NUM_RATERS,), "names": None}
    return f


def make_tasks(config: BuildConfig) -> tuple[list[SequenceTask], list[SequenceTask]]:
    """Deterministic scenario and seed per sequence; train and pool seeds never collide."""
    names = sorted(config.scenario_weights)
    w = np.array([config.scenario_weights[n] for n in names], dtype=float)
    rng = np.random.default_rng(config.seed)
    out = []
    for split, count, tag, offset in (("train", config.num_train_sequences, "t", 0),
                                      ("pool", config.num_pool_sequences, "v", 5_000_000)):
        picks = rng.choice(len(names), size=count, p=w / w.sum())
        tasks = []
        for i, k in enumerate(picks):
            sc = SCENARIOS[names[k]]
            tasks.append(SequenceTask(f"{sc.id_prefix}-{tag}{i:05d}", sc.name,
                                      config.seed * 10_000_019 + offset + i, split == "pool",
                                      config.frame_every_s))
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


def _write(root: Path, seqs: Iterable[SequenceData], labelled: bool, table: list[dict]) -> None:
    with lerobot_writer(root, features(labelled), FPS) as ds:
        for ep, seq in enumerate(seqs):
            for fr in seq.frames:
                ds.add_frame({**fr, "task": TASK})
            ds.save_episode()
            table.append({"episode_index": ep, "sequence_id": seq.task.sequence_id, "scenario": seq.task.scenario,
                          "seed": seq.task.seed, "num_frames": len(seq.frames), "frame_times_s": seq.frame_times_s,
                          "style": seq.style, **({"raters": seq.raters} if labelled else {})})
    (root / "meta" / SEQUENCES_FILE).write_text(json.dumps(
        [{"episode_index": r["episode_index"], "sequence_id": r["sequence_id"], "scenario": r["scenario"]}
         for r in table], indent=0))


def build_benchmark(out: str | Path, config: BuildConfig, workers: int | None = None,
                    overwrite: bool = False) -> Path:
    """Build into ``out`` (see module doc) and return it. Reuses an existing build with the same hash."""
    import datasets as hf_datasets
    from dial_trl.benchmark.card import write_card
    from dial_trl.benchmark.properties import measure_properties

    hf_datasets.disable_progress_bars()
    out = Path(out).resolve()
    digest = config.content_hash()
    if out.exists():
        meta = out / META_FILE
        found = json.loads(meta.read_text()).get("content_hash") if meta.exists() else None
        if found == digest and not overwrite:
            print(f"[build] {out} already holds this build (hash {digest}); reusing it")
            return out
        if not overwrite:
            raise FileExistsError(
                f"{out} exists and holds {'build ' + found if found else 'something that is not a benchmark build'}"
                f", not {digest}. Choose another --out, or pass --overwrite to replace it.")
    workers = workers or max(1, min(os.cpu_count() or 1, 8))
    tmp = out.parent / f".{out.name}.building-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    t0 = time.perf_counter()
    try:
        train_tasks, pool_tasks = make_tasks(config)
        tables: dict[str, list[dict]] = {"train": [], "rfs_pool": []}
        _write(tmp / TRAIN_DIR, _run_tasks(train_tasks, workers, "train sequences"), False, tables["train"])
        _write(tmp / POOL_DIR, _run_tasks(pool_tasks, workers, "rfs pool sequences"), True, tables["rfs_pool"])
        meta = {"benchmark_version": BENCHMARK_VERSION, "content_hash": digest, "config": asdict(config),
                "fps": FPS, "sequences": tables, "build_seconds": None, "properties": None}
        (tmp / META_FILE).write_text(json.dumps(meta))
        meta["properties"] = measure_properties(tmp)
        meta["build_seconds"] = round(time.perf_counter() - t0, 1)
        (tmp / META_FILE).write_text(json.dumps(meta, indent=1))
        write_card(tmp, meta)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)  # nothing half-built survives an error or Ctrl-C
        raise
    if out.exists():
        shutil.rmtree(out)
    tmp.rename(out)
    return out
