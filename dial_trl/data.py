"""Load LeRobot datasets in the frame schema (:mod:`dial_trl.keys`) into in-memory TensorDicts.

Works for the embedded benchmark and for converted WOD-E2E data alike: a dataset root is a LeRobot v3 dataset
whose features are the schema keys, plus ``meta/dial_sequences.json`` mapping each episode to its sequence id.
Datasets here are small (thousands of frames), so the whole table is read once with the Arrow-backed
``hf_dataset`` rather than item by item; images stay uint8 to keep memory at a quarter.
"""

from __future__ import annotations

import contextlib
import json
import shutil
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import torch
from tensordict import TensorDict

from dial_trl import keys

SEQUENCES_FILE = "dial_sequences.json"
BUILD_HINT = "build it with: python tools/build_dataset.py --preset default --out {path}"


@contextlib.contextmanager
def lerobot_writer(root: Path, features: dict, fps: int) -> Iterator:
    """Create a LeRobot dataset at ``root`` (which must not exist), yield it, finalize it on success.

    On any error (Ctrl-C included) the dataset is flushed and ``root`` removed: LeRobot flushes buffered metadata
    when the object is garbage-collected, which would otherwise recreate a directory already cleaned up.
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset.create(repo_id=f"local/{root.name}", root=root, fps=fps, features=features,
                               use_videos=False, video_backend="pyav")
    try:
        yield ds
        ds.finalize()
    except BaseException:
        with contextlib.suppress(Exception):
            ds.finalize()
        shutil.rmtree(root, ignore_errors=True)
        raise


class DatasetError(ValueError):
    """A dataset directory is missing, incomplete, corrupt or of another schema."""


@dataclass
class FrameTable:
    """All frames of one LeRobot dataset. ``frames`` has batch size [N]; ``sequence_ids[e]`` names episode e."""

    root: Path
    frames: TensorDict
    sequence_ids: list[str]
    scenarios: list[str]

    def frame_sequence_ids(self) -> list[str]:
        return [self.sequence_ids[int(e)] for e in self.frames[keys.EPISODE_INDEX]]


def _shape_for(key: str, value: torch.Tensor, n: int) -> torch.Tensor:
    if key in (keys.INIT_SPEED, keys.ROUTE, keys.INTENT):
        return value.reshape(n, 1)
    return value


def load_frames(root: str | Path, image_keys: tuple[str, ...] | None = None) -> FrameTable:
    """Read a LeRobot dataset at ``root`` (offline, no hub call) into a :class:`FrameTable`.

    ``image_keys`` restricts which image features are loaded (default: every ``observation.images.*``).
    Raises :class:`DatasetError` naming the path and the fix when the directory is not a usable dataset.
    """
    root = Path(root)
    if not (root / "meta" / "info.json").exists():
        raise DatasetError(f"no LeRobot dataset at {root} (meta/info.json missing); " + BUILD_HINT.format(
            path=root.parent if root.name in ("train", "rfs_pool") else root))
    seq_file = root / "meta" / SEQUENCES_FILE
    if not seq_file.exists():
        raise DatasetError(f"{seq_file} is missing: {root} was not written by dial_trl's builder or converter")
    try:
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        import datasets as hf_datasets

        hf_datasets.disable_progress_bars()
        ds = LeRobotDataset(repo_id=f"local/{root.name}", root=root, video_backend="pyav")
        table = ds.hf_dataset.with_format("torch")[:]
    except Exception as err:  # lerobot/arrow raise many types for a damaged directory
        raise DatasetError(f"could not read the LeRobot dataset at {root}: {err!r}. Delete it and rebuild: "
                           + BUILD_HINT.format(path=root.parent)) from err
    missing = [k for k in (keys.STATE, keys.INIT_SPEED, keys.ROUTE, keys.ACTION, keys.INTENT) if k not in table]
    if missing:
        raise DatasetError(f"{root} lacks schema features {missing}; it is not a dial_trl frame dataset")
    n = len(table[keys.ACTION])
    out = {}
    for k, v in table.items():
        if not torch.is_tensor(v):
            continue
        if k.startswith("observation.images."):
            if image_keys is not None and k not in image_keys:
                continue
            v = (v * 255.0).round().to(torch.uint8) if v.is_floating_point() else v
        out[k] = _shape_for(k, v, n)
    seqs = json.loads(seq_file.read_text())
    seqs = sorted(seqs, key=lambda r: r["episode_index"])
    if [r["episode_index"] for r in seqs] != list(range(len(seqs))) or int(out[keys.EPISODE_INDEX].max()) >= len(seqs):
        raise DatasetError(f"{seq_file} does not match the dataset's episodes")
    return FrameTable(root, TensorDict(out, batch_size=[n]), [r["sequence_id"] for r in seqs],
                      [r.get("scenario", "") for r in seqs])


@dataclass
class Benchmark:
    """A built embedded benchmark: the SFT training frames and the rater-labelled RFS pool."""

    root: Path
    meta: dict
    train: FrameTable
    pool: FrameTable


def load_benchmark(root: str | Path, image_keys: tuple[str, ...] | None = None) -> Benchmark:
    """Load a directory written by :func:`dial_trl.benchmark.build.build_benchmark` (or a converted WOD-E2E root
    with ``train_dir``/``pool_dir`` named in its meta, :func:`dial_trl.wod.convert.write_benchmark_meta`)."""
    from dial_trl.benchmark.build import BENCHMARK_VERSION, META_FILE, POOL_DIR, TRAIN_DIR

    root = Path(root)
    meta_file = root / META_FILE
    if not meta_file.exists():
        raise DatasetError(f"no benchmark at {root} ({META_FILE} missing); " + BUILD_HINT.format(path=root))
    try:
        meta = json.loads(meta_file.read_text())
    except json.JSONDecodeError as err:
        raise DatasetError(f"{meta_file} is corrupt ({err}); delete {root} and rebuild") from err
    if meta.get("benchmark_version") != BENCHMARK_VERSION:
        raise DatasetError(f"{root} was built by benchmark version {meta.get('benchmark_version')}, this code "
                           f"reads version {BENCHMARK_VERSION}; rebuild it into a new directory")
    pool_dir, train_dir = root / meta.get("pool_dir", POOL_DIR), root / meta.get("train_dir", TRAIN_DIR)
    pool = load_frames(pool_dir, image_keys)
    if keys.RATER_TRAJECTORIES not in pool.frames.keys():
        raise DatasetError(f"{pool_dir} has no rater annotations")
    return Benchmark(root, meta, load_frames(train_dir, image_keys), pool)
