"""The on-disk format of our datasets, and its loader: every writer (the highway-env benchmark build, the WOD-E2E
converter) writes *into* this format and imports nothing from the other.

A **benchmark root** holds ``benchmark.json`` (:data:`META_FILE`: the layout version, a content hash, and the
names of its two splits) and two LeRobot v3 datasets: the SFT training split (:data:`TRAIN_DIR`, or the meta's
``train_dir``) and the rater-labelled RFS pool (:data:`POOL_DIR`, or ``pool_dir``). Each split's features are the
frame schema (:func:`features`, :data:`SCHEMA`, key names in :mod:`dial_trl.keys`), plus optionally
``meta/dial_sequences.json`` (:data:`SEQUENCES_FILE`) mapping each episode to its sequence id; any other LeRobot
dataset with the schema features loads too, its episodes named ``episode_NNNNNN``. :data:`LAYOUT_VERSION` changes
when this layout does.

Datasets here are small (thousands of frames), so the whole table is read once with the Arrow-backed
``hf_dataset`` rather than item by item; images stay uint8 to keep memory at a quarter.
"""

from __future__ import annotations

import contextlib
import json
import shutil
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict

from dial_trl import keys
from dial_trl.files import file_sha256

#: Version of the layout below (a benchmark.json of an older dial_trl has only ``benchmark_version``, which was the
#: layout version until both were separated).
LAYOUT_VERSION = 3
META_FILE = "benchmark.json"
TRAIN_DIR = "train"
POOL_DIR = "rfs_pool"
#: Optional third split: counterfactual demonstrations (other maneuvers from the training frames' states).
COUNTERFACTUAL_DIR = "train_counterfactual"
SEQUENCES_FILE = "dial_sequences.json"
BUILD_HINT = "build it with: python tools/build_dataset.py --preset default --out {path}"


def read_sequences(path: Path) -> list[dict]:
    """The rows of ``meta/dial_sequences.json``: ``[{"episode_index": int, "sequence_id": str}, ...]``; a file that
    is not such a list is a :class:`DatasetError` naming it."""
    try:
        rows = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise DatasetError(f"{path} is not readable JSON ({' '.join(str(err).split())}); rebuild the dataset") from None
    ok = isinstance(rows, list) and all(
        isinstance(r, dict)
        and isinstance(r.get("episode_index"), int)
        and not isinstance(r.get("episode_index"), bool)
        and isinstance(r.get("sequence_id"), str)
        for r in rows
    )
    if not ok:
        raise DatasetError(
            f'{path} must be a list of {{"episode_index": <int>, "sequence_id": <str>}} rows; rebuild the dataset'
        )
    return rows


def episode_stats_any_length(episode_data: dict, features: dict, quantile_list: list[float] | None = None) -> dict:
    """LeRobot's ``compute_episode_stats``, with 1-frame episodes of multi-dimensional features reduced like
    longer ones.

    LeRobot 0.6.1 reduces a feature of per-frame shape (16, 6) to per-column statistics of shape (6,) when an
    episode has two or more frames, but keeps the full (16, 6) for a 1-frame episode, so a dataset mixing both
    (real WOD-E2E validation runs: mostly one rated frame, some two) fails to aggregate its statistics ("all input
    arrays must have the same shape"). For such a feature of a 1-frame episode we compute the statistics of the
    frame stacked twice: the same rows, so min, max, mean, std and quantiles are the frame's own, in the shape of
    the longer episodes; ``count`` stays 1.
    """
    from lerobot.datasets import compute_stats

    out = compute_stats.compute_episode_stats(episode_data, features, quantile_list)
    for key, data in episode_data.items():
        if features[key]["dtype"] in ("image", "video", "string", "language"):
            continue
        if isinstance(data, np.ndarray) and data.ndim >= 3 and data.shape[0] == 1:
            stats = compute_stats.get_feature_stats(
                np.concatenate([data, data]), axis=0, keepdims=False, quantile_list=quantile_list
            )
            stats["count"] = np.array([1])
            out[key] = stats
    return out


@contextlib.contextmanager
def lerobot_writer(root: Path, features: dict, fps: int) -> Iterator:
    """Create a LeRobot dataset at ``root`` (which must not exist), yield it, finalize it on success.

    Episode statistics use :func:`episode_stats_any_length` while the writer is open. On any error (Ctrl-C and a
    full disk included) the dataset is flushed and ``root`` removed, and removed again after a garbage collection:
    LeRobot flushes buffered metadata when the object is collected, which would otherwise recreate files in a
    directory already cleaned up.
    """
    import gc

    from lerobot.datasets import dataset_writer
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    original = dataset_writer.compute_episode_stats
    dataset_writer.compute_episode_stats = episode_stats_any_length
    try:
        ds = LeRobotDataset.create(
            repo_id=f"local/{root.name}",
            root=root,
            fps=fps,
            features=features,
            robot_type=ROBOT_TYPE,
            use_videos=False,
            video_backend="pyav",
        )
        try:
            yield ds
            ds.finalize()
        except BaseException:
            with contextlib.suppress(BaseException):
                ds.finalize()
            del ds
            gc.collect()
            shutil.rmtree(root, ignore_errors=True)
            raise
    finally:
        dataset_writer.compute_episode_stats = original


def card_front_matter(tags: list[str], *, dataset: bool, license: str = "apache-2.0", license_name: str = "") -> str:
    """The YAML front matter of a dataset card (Hugging Face's card metadata, as LeRobot writes it): license
    (``other`` with a ``license_name`` for data under its own terms), tags, task category and, for a LeRobot dataset
    directory (``dataset``), its parquet files as the default config."""
    lines = ["---", f"license: {license}", *([f"license_name: {license_name}"] if license_name else [])]
    lines += ["task_categories:", "- robotics", "tags:"]
    lines += [f"- {t}" for t in ["LeRobot", "dial_trl", *tags]]
    if dataset:
        lines += ["configs:", "- config_name: default", "  data_files: data/*/*.parquet"]
    return "\n".join([*lines, "---", ""]) + "\n"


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


def frames_to_tensordict(frames: Sequence[Mapping[str, Any]]) -> TensorDict:
    """Frames as the simulator makes them (numpy arrays per key; images H x W x 3 uint8) → the tensors
    :func:`load_frames` gives for the same frames read back from LeRobot (images 3 x H x W uint8, scalars [N, 1]).
    The closed-loop evaluation feeds a policy through this, so it sees exactly what it was trained on."""
    if not frames:
        raise ValueError("no frames")
    n = len(frames)
    out = {}
    for k in frames[0]:
        v = torch.as_tensor(np.stack([np.asarray(f[k]) for f in frames]))
        if k.startswith("observation.images."):
            v = v.permute(0, 3, 1, 2).contiguous()
        out[k] = _shape_for(k, v, n)
    return TensorDict(out, batch_size=[n])


#: Expected per-frame shapes and dtypes of the schema features (images: any H x W, 3 channels).
SCHEMA: dict[str, tuple[tuple[int, ...], str]] = {
    keys.STATE: ((keys.PAST_STEPS, keys.STATE_DIM), "float32"),
    keys.INIT_SPEED: ((1,), "float32"),
    keys.ROUTE: ((1,), "int64"),
    keys.ACTION: ((keys.FUTURE_STEPS, keys.WAYPOINT_DIM), "float32"),
    keys.INTENT: ((1,), "int64"),
}
#: Names of each dim of the schema features (LeRobot's feature ``names``; images: height, width, channels). The
#: elements: state x, y, vx, vy, ax, ay; waypoints and rater trajectories x, y (dial_trl.keys).
FEATURE_NAMES: dict[str, list[str]] = {
    keys.STATE: ["past_step", "x_y_vx_vy_ax_ay"],
    keys.INIT_SPEED: ["speed"],
    keys.ROUTE: ["route"],
    keys.ACTION: ["waypoint", "x_y"],
    keys.INTENT: ["intent"],
    keys.RATER_TRAJECTORIES: ["rater", "waypoint", "x_y"],
    keys.RATER_SCORES: ["rater"],
    keys.RATER_MASK: ["rater"],
}
#: LeRobot's ``robot_type`` of the frame datasets: the ego car (the benchmark's and WOD-E2E's alike).
ROBOT_TYPE = "ego_car"
RATER_SCHEMA: dict[str, tuple[tuple[int, ...], str]] = {
    keys.RATER_TRAJECTORIES: ((keys.NUM_RATERS, keys.FUTURE_STEPS, 2), "float32"),
    keys.RATER_SCORES: ((keys.NUM_RATERS,), "float32"),
    keys.RATER_MASK: ((keys.NUM_RATERS,), "int64"),
}


def features(
    images: Mapping[str, tuple[int, int]], *, labelled: bool, rater_mask: bool = False
) -> dict[str, dict[str, Any]]:
    """LeRobot feature specs of a split in the frame schema: :data:`SCHEMA`, one RGB ``image`` feature per entry of
    ``images`` (key → (height, width)), and for a rater-labelled split the rater trajectories and scores
    (:data:`RATER_SCHEMA`; ``rater_mask`` adds the mask of real raters, needed where frames have fewer than
    ``keys.NUM_RATERS``)."""

    def spec(key: str) -> dict[str, Any]:
        shape, dtype = {**SCHEMA, **RATER_SCHEMA}[key]
        return {"dtype": dtype, "shape": shape, "names": FEATURE_NAMES[key]}

    f = {k: spec(k) for k in (keys.STATE, keys.INIT_SPEED, keys.ROUTE)}
    for key, (h, w) in images.items():
        f[key] = {"dtype": "image", "shape": (h, w, 3), "names": ["height", "width", "channels"]}
    f.update({k: spec(k) for k in (keys.ACTION, keys.INTENT)})
    if labelled:
        f.update({k: spec(k) for k in (keys.RATER_TRAJECTORIES, keys.RATER_SCORES)})
        if rater_mask:
            f[keys.RATER_MASK] = spec(keys.RATER_MASK)
    return f


def dataset_dirs(meta: Mapping[str, Any]) -> tuple[str, ...]:
    """The dataset folders of a build, as its ``benchmark.json`` names them (a converted WOD-E2E build names its
    own; the embedded builds use the default names)."""
    return (
        meta.get("train_dir", TRAIN_DIR),
        meta.get("pool_dir", POOL_DIR),
        meta.get("counterfactual_dir", COUNTERFACTUAL_DIR),
    )


def manifest_files(root: Path, dirs: Sequence[str] = (TRAIN_DIR, POOL_DIR, COUNTERFACTUAL_DIR)) -> list[Path]:
    """The data files a build's manifest covers: every file under its dataset folders ``dirs``."""
    return [f for sub in dict.fromkeys(dirs) for f in sorted((root / sub).rglob("*")) if f.is_file()]


def file_manifest(root: Path, dirs: Sequence[str] = (TRAIN_DIR, POOL_DIR, COUNTERFACTUAL_DIR)) -> dict[str, str]:
    """sha256 of every file under a build's dataset folders (relative path → digest), the ``files`` of its
    ``benchmark.json``: a loader that verifies a build compares the two."""
    return {str(f.relative_to(root)): file_sha256(f) for f in manifest_files(root, dirs)}


def layout_version(meta: Mapping[str, Any]) -> Any:
    """The layout version a ``benchmark.json`` declares."""
    return meta.get("layout_version", meta.get("benchmark_version"))


def _read_info(root: Path) -> dict:
    """``meta/info.json``, checked to be a LeRobot dataset of the version the pinned LeRobot reads, *before*
    LeRobot opens it (for another version LeRobot would look the dataset up on the hub)."""
    info_file = root / "meta" / "info.json"
    try:
        info = json.loads(info_file.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise DatasetError(f"{info_file} is unreadable or corrupt ({err}); rebuild or re-convert {root}") from err
    from lerobot.datasets.dataset_metadata import CODEBASE_VERSION

    if info.get("codebase_version") != CODEBASE_VERSION:
        raise DatasetError(
            f"{info_file}: LeRobot format {info.get('codebase_version')!r}, this LeRobot reads "
            f"{CODEBASE_VERSION!r}; rebuild or re-convert {root} with this version"
        )
    feats = info.get("features", {})
    missing = [k for k in SCHEMA if k not in feats]
    if missing:
        raise DatasetError(
            f"{info_file}: the dataset lacks the schema features {missing} (dial_trl/keys.py); it "
            "is not a dial_trl frame dataset"
        )
    for k, (shape, dtype) in {**SCHEMA, **RATER_SCHEMA}.items():
        if k in feats and (tuple(feats[k].get("shape", ())) != shape or feats[k].get("dtype") != dtype):
            raise DatasetError(
                f"{info_file}: feature {k!r} is {feats[k].get('dtype')} {feats[k].get('shape')}, "
                f"the schema says {dtype} {list(shape)}"
            )
    return info


def _locate_frame(root: Path, frame: int) -> str:
    """The data file holding global frame ``frame`` (only used to word an error)."""
    try:
        import pyarrow.parquet as pq

        for f in sorted((root / "data").rglob("*.parquet")):
            idx = pq.read_table(f, columns=["index"]).column("index").to_pylist()
            if frame in idx:
                return str(f)
    except Exception:  # the error being reported matters more than where it is
        pass
    return str(root / "data")


def _corrupt_files(root: Path) -> list[str]:
    import pyarrow.parquet as pq

    bad = []
    for f in sorted(root.rglob("*.parquet")):
        try:
            pq.read_metadata(f)
        except Exception:
            bad.append(str(f))
    return bad


def validate_frames(root: Path, frames: dict[str, torch.Tensor], sequence_of: list[str]) -> None:
    """Check values a loader would otherwise pass on silently: finite numbers, intents and routes in range, rater
    scores in {-1} U [0, 10], a real rater in every frame. Raises :class:`DatasetError` naming the file, feature,
    frame and sequence of the first bad value."""
    from dial_trl.intents import NUM_INTENTS

    def fail(key: str, rows: torch.Tensor, what: str) -> None:
        i = int(rows.nonzero()[0, 0])
        raise DatasetError(
            f"{_locate_frame(root, i)}: feature {key!r} {what} at frame {i} (sequence "
            f"{sequence_of[i]}); {int(rows.sum())} frame(s) affected. Fix or drop those frames and "
            "rebuild / re-convert"
        )

    for k, v in frames.items():
        if v.is_floating_point():
            bad = ~torch.isfinite(v).reshape(v.shape[0], -1).all(-1)
            if bad.any():
                fail(k, bad, "has NaN or inf")
    intent = frames[keys.INTENT].reshape(-1)
    if ((intent < 0) | (intent >= NUM_INTENTS)).any():
        fail(keys.INTENT, (intent < 0) | (intent >= NUM_INTENTS), f"is outside 0..{NUM_INTENTS - 1}")
    route = frames[keys.ROUTE].reshape(-1)
    if ((route < 0) | (route > 3)).any():
        fail(keys.ROUTE, (route < 0) | (route > 3), "is outside 0..3")
    if keys.RATER_SCORES in frames:
        y = frames[keys.RATER_SCORES]
        ok = (y == -1) | ((y >= 0) & (y <= 10))
        if not ok.all():
            fail(keys.RATER_SCORES, ~ok.all(-1), "is outside {-1} U [0, 10]")
        real = frames[keys.RATER_MASK] & (y >= 0)
        if not real.any(-1).all():
            fail(keys.RATER_SCORES, ~real.any(-1), "has no rated (score >= 0, unmasked) rater")


def load_frames(root: str | Path, image_keys: tuple[str, ...] | None = None) -> FrameTable:
    """Read a LeRobot dataset at ``root`` (offline, no hub call) into a :class:`FrameTable`.

    ``image_keys`` restricts which image features are loaded (default: every ``observation.images.*``); a key the
    dataset lacks is an error listing the ones it has. Values are validated (:func:`validate_frames`). Raises
    :class:`DatasetError` naming the path, the problem and the fix when the directory is not a usable dataset.
    """
    root = Path(root)
    if not (root / "meta" / "info.json").exists():
        where = root.parent if root.name in ("train", "rfs_pool") else root
        raise DatasetError(
            f"no LeRobot dataset at {root} (meta/info.json missing); "
            + (
                BUILD_HINT.format(path=where)
                if not where.exists() or not any(where.iterdir())
                else "point at a dataset built by tools/build_dataset.py or tools/convert_wod_e2e.py"
            )
        )
    info = _read_info(root)
    available = sorted(k for k, f in info["features"].items() if f.get("dtype") in ("image", "video"))
    unknown = [k for k in (image_keys or ()) if k not in available]
    if unknown:
        raise DatasetError(f"{root} has no image feature {unknown}; it has {available} (--data.image_keys)")
    seq_file = root / "meta" / SEQUENCES_FILE
    try:
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        import datasets as hf_datasets

        hf_datasets.disable_progress_bars()
        ds = LeRobotDataset(repo_id=f"local/{root.name}", root=root, video_backend="pyav")
        table = ds.hf_dataset.with_format("torch")[:]
    except Exception as err:  # lerobot/arrow raise many types for a damaged directory
        from dial_trl.files import is_disk_full

        if is_disk_full(err) or isinstance(err, PermissionError):  # the reader's own cache, not the dataset
            raise DatasetError(
                f"could not read the LeRobot dataset at {root}: writing its cache failed ({err}); the dataset itself "
                "may be intact: free space (or fix permissions) where Hugging Face datasets caches (HF_HOME) and retry"
            ) from err
        bad = _corrupt_files(root)
        what = f"corrupt file(s) {bad}" if bad else repr(err)
        raise DatasetError(
            f"could not read the LeRobot dataset at {root}: {what}. Delete it and rebuild / re-convert it"
        ) from err
    n = len(table[keys.ACTION])
    if n == 0:
        raise DatasetError(f"{root} holds no frames")
    out = {}
    for k, v in table.items():
        if not torch.is_tensor(v):
            continue
        if k.startswith("observation.images."):
            if image_keys is not None and k not in image_keys:
                continue
            v = (v * 255.0).round().to(torch.uint8) if v.is_floating_point() else v
        out[k] = _shape_for(k, v, n)
    if keys.RATER_SCORES in out:
        out[keys.RATER_MASK] = (
            out[keys.RATER_MASK].bool()
            if keys.RATER_MASK in out
            else torch.ones_like(out[keys.RATER_SCORES], dtype=torch.bool)
        )
    if seq_file.exists():
        seqs = read_sequences(seq_file)
    else:  # a plain LeRobot dataset with our features: one sequence per episode, named after it
        seqs = [
            {"episode_index": e, "sequence_id": f"episode_{e:06d}"}
            for e in range(int(out[keys.EPISODE_INDEX].max()) + 1)
        ]
    seqs = sorted(seqs, key=lambda r: r["episode_index"])
    if [r["episode_index"] for r in seqs] != list(range(len(seqs))) or int(out[keys.EPISODE_INDEX].max()) >= len(seqs):
        raise DatasetError(f"{seq_file} does not match the dataset's episodes")
    ids = [r["sequence_id"] for r in seqs]
    validate_frames(root, out, [ids[int(e)] for e in out[keys.EPISODE_INDEX]])
    return FrameTable(root, TensorDict(out, batch_size=[n]), ids, [r.get("scenario", "") for r in seqs])


@dataclass
class Benchmark:
    """A built embedded benchmark: the SFT training frames and the rater-labelled RFS pool."""

    root: Path
    meta: dict
    train: FrameTable
    pool: FrameTable
    counterfactual: FrameTable | None = None  # extra demonstrations of other intents, when the build has them


def load_benchmark(root: str | Path, image_keys: tuple[str, ...] | None = None) -> Benchmark:
    """Load a directory written by :func:`dial_trl.benchmark.build.build_benchmark` (or a converted WOD-E2E root
    with ``train_dir``/``pool_dir`` named in its meta, :func:`dial_trl.wod.convert.write_benchmark_meta`)."""
    root = Path(root)
    meta_file = root / META_FILE
    if not meta_file.exists():
        empty = not root.exists() or (root.is_dir() and not any(root.iterdir()))
        raise DatasetError(
            f"no benchmark at {root} ({META_FILE} missing); "
            + (
                BUILD_HINT.format(path=root)
                if empty
                else "it is not a benchmark directory: point --data.dataset at a "
                "directory written by tools/build_dataset.py (or a converted WOD-E2E root)"
            )
        )
    try:
        meta = json.loads(meta_file.read_text())
    except json.JSONDecodeError as err:
        raise DatasetError(f"{meta_file} is corrupt ({err}); delete {root} and rebuild") from err
    if layout_version(meta) != LAYOUT_VERSION:
        raise DatasetError(
            f"{root} was built by benchmark version {layout_version(meta)}, this code "
            f"reads version {LAYOUT_VERSION}; rebuild it into a new directory"
        )
    pool_dir, train_dir = root / meta.get("pool_dir", POOL_DIR), root / meta.get("train_dir", TRAIN_DIR)
    pool = load_frames(pool_dir, image_keys)
    if keys.RATER_TRAJECTORIES not in pool.frames.keys():
        raise DatasetError(f"{pool_dir} has no rater annotations")
    cf_dir = meta.get("counterfactual_dir")
    counterfactual = load_frames(root / cf_dir, image_keys) if cf_dir else None
    return Benchmark(root, meta, load_frames(train_dir, image_keys), pool, counterfactual)


def intent_weights(intents: torch.Tensor, balance: float) -> torch.Tensor | None:
    """Per-frame sampling weights ∝ (frequency of the frame's intent)^−balance (None for 0: uniform frames).
    ``balance`` 1 makes every intent present equally likely per draw."""
    if balance == 0:
        return None
    counts = torch.bincount(intents.long(), minlength=int(intents.max()) + 1).double()
    return counts[intents.long()].pow(-balance)
