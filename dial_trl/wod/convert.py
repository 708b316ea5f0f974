"""WOD-E2E TFRecords → LeRobot datasets in the embedded benchmark's schema (:mod:`dial_trl.keys`).

Two passes with bounded memory:

1. **Index** every record of every shard (sequence id and frame index from ``context.name``, timestamp, file,
   byte offset). Shards shuffle frames across sequences; the index restores time order per sequence. It is saved
   as ``<out>.parts/index.json``, keyed by every input's path, size and mtime and the options, so an interrupted
   conversion does not re-read the shards, and a conversion of other inputs never reuses it (nor its parts).
2. **Write** the sequences in sorted id order, one record in memory at a time, as LeRobot *parts* of
   ``sequences_per_part`` sequences each (every part is written to a temporary directory and renamed when
   finalized, so a restart skips finished parts). The parts are then merged into ``<out>`` by streaming their
   frames into one new LeRobot dataset (lerobot 0.6.1's ``aggregate_datasets`` fails on multi-dimensional array
   features, so the merge is ours).

Per frame: ``observation.state`` from ``past_states`` (x, y, vx, vy, ax, ay), ``observation.init_speed`` =
hypot(vx, vy) of the last past state, ``observation.route`` from the record's routing ``intent``, ``action`` =
``future_states`` positions (zeros on the test split, which has none), ``intent`` = the rule-based label of the
future (:func:`dial_trl.intents.label_intents`), and one LeRobot image feature per selected camera
(``observation.images.front`` …), decoded from JPEG and resized. On ``split="val"`` only rater-labelled frames are
kept, with ``rater.trajectories``/``rater.scores`` padded as the official metric pads and ``rater.mask`` marking the
padding (so training rewards weight each real rater once); frames whose raters are all
unrated (score −1 or missing) or absent are filtered and counted in the dataset card.
"""

from __future__ import annotations

import io
import json
import os
import re
import shutil
from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from dial_trl import keys
from dial_trl.data import (
    LAYOUT_VERSION,
    META_FILE,
    SEQUENCES_FILE,
    card_front_matter,
    features,
    file_manifest,
    lerobot_writer,
)
from dial_trl.intents import label_intents
from dial_trl.rewards.rfs import pad_rater_trajectories
from dial_trl.wod.proto import CAMERA_NAMES, E2EDFrame
from dial_trl.wod.tfrecord import TFRecordError, iter_records, read_record_at

CAMERAS_FILE = "dial_cameras.json"
FPS = 10  # WOD-E2E cameras run at 10 Hz


@dataclass
class ConvertOptions:
    split: str = "train"  # train | val | test
    cameras: tuple[str, ...] = ("FRONT_LEFT", "FRONT", "FRONT_RIGHT")
    image_size: tuple[int, int] = (64, 96)  # H, W
    sequences_per_part: int = 50
    verify_crc: bool = True


@dataclass
class ConvertStats:
    records: int = 0
    sequences: int = 0
    frames_written: int = 0
    frames_without_raters: int = 0
    unrated_rater_trajectories: int = 0
    missing_camera_images: int = 0
    extra: dict = field(default_factory=dict)


def camera_key(name: str) -> str:
    return f"observation.images.{name.lower()}"


def split_name(context_name: str) -> tuple[str, int]:
    """``"<sequence_id>-<frame_index>"`` → (sequence_id, frame_index)."""
    seq, _, idx = context_name.rpartition("-")
    if not seq or not idx.isdigit():
        raise ValueError(f"context.name {context_name!r} is not '<sequence_id>-<frame_index>'")
    return seq, int(idx)


def decode_frame(data: bytes, path: Path, offset: int) -> E2EDFrame:
    """Parse one record's payload; an undecodable one is a :class:`TFRecordError` naming file and offset."""
    from google.protobuf.message import DecodeError

    try:
        return E2EDFrame.FromString(data)
    except DecodeError as err:
        raise TFRecordError(
            f"{path}: the record at byte offset {offset} is not an E2EDFrame ({err}); the file is "
            "damaged or not a WOD-E2E shard"
        ) from err


def inputs_key(paths: list[Path], options: ConvertOptions) -> dict:
    """What an index and its parts were made from: every input's path, size and mtime, and the options."""
    files = []
    for p in paths:
        st = p.stat()
        files.append({"path": str(p.resolve()), "size": st.st_size, "mtime_ns": st.st_mtime_ns})
    return {"files": files, "options": json.loads(json.dumps(asdict(options)))}


class InputsChanged(ValueError):
    """An input shard changed while the converter read it (:func:`check_unchanged`)."""


def check_unchanged(paths: list[Path], key: dict, options: ConvertOptions) -> None:
    """Refuse inputs that changed since ``key`` was taken (a shard still being downloaded or written): what was
    read of them is not what they hold now, so nothing of it is kept (:func:`convert_wod_e2e` removes its index,
    parts and merge)."""
    now = inputs_key(paths, options)
    for was, new in zip(key["files"], now["files"], strict=True):
        if was != new:
            raise InputsChanged(
                f"{was['path']} changed while it was read (size {was['size']} -> {new['size']} bytes): convert it "
                "once it is complete"
            )


def build_index(paths: list[Path], verify: bool = True) -> list[dict]:
    from tqdm import tqdm

    index = []
    for shard, path in enumerate(paths):
        for offset, data in tqdm(iter_records(path, verify), desc=f"index {path.name}", unit="rec", leave=False):
            rec = decode_frame(data, path, offset)
            seq, idx = split_name(rec.frame.context.name)
            index.append(
                {"sequence": seq, "frame": idx, "t": int(rec.frame.timestamp_micros), "shard": shard, "offset": offset}
            )
    return index


def split_features(options: ConvertOptions) -> dict[str, dict]:
    """The LeRobot features of a converted split: the frame schema with one image per camera; ``val`` (the
    rater-labelled pool) adds rater trajectories, scores and the mask of real raters (frames may have fewer)."""
    return features(
        {camera_key(cam): tuple(options.image_size) for cam in options.cameras},
        labelled=options.split == "val",
        rater_mask=True,
    )


def _states(traj, n: int, what: str, name: str) -> np.ndarray:  # noqa: ANN001
    cols = [traj.pos_x, traj.pos_y, traj.vel_x, traj.vel_y, traj.accel_x, traj.accel_y]
    if len(traj.pos_x) != n:
        raise ValueError(f"{name}: {what} has {len(traj.pos_x)} points, expected {n}")
    return np.stack([np.asarray(c, dtype=np.float32) if len(c) == n else np.zeros(n, np.float32) for c in cols], 1)


def _image(rec, cam: str, size: tuple[int, int], stats: ConvertStats) -> np.ndarray:  # noqa: ANN001
    from PIL import Image

    want = CAMERA_NAMES[cam]
    for img in rec.frame.images:
        if img.name == want and img.image:
            pic = Image.open(io.BytesIO(img.image)).convert("RGB").resize((size[1], size[0]), Image.BILINEAR)
            return np.asarray(pic, dtype=np.uint8)
    stats.missing_camera_images += 1
    return np.zeros((*size, 3), dtype=np.uint8)


def record_to_frame(rec, options: ConvertOptions, stats: ConvertStats) -> dict[str, np.ndarray] | None:  # noqa: ANN001
    """One record → frame arrays (None when a val frame has no usable raters)."""
    name = rec.frame.context.name
    past = _states(rec.past_states, keys.PAST_STEPS, "past_states", name)
    init_speed = float(np.hypot(past[-1, 2], past[-1, 3]))
    if len(rec.future_states.pos_x) == keys.FUTURE_STEPS:
        action = np.stack([rec.future_states.pos_x, rec.future_states.pos_y], 1).astype(np.float32)
        intent = int(label_intents(torch.as_tensor(action[None]), torch.tensor([init_speed]))[0])
    elif options.split == "test":
        action, intent = np.zeros((keys.FUTURE_STEPS, 2), np.float32), 0
    else:
        raise ValueError(f"{name}: future_states has {len(rec.future_states.pos_x)} points, expected 20")
    frame = {
        keys.STATE: past,
        keys.INIT_SPEED: np.array([init_speed], np.float32),
        keys.ROUTE: np.array([int(rec.intent)], np.int64),
        keys.ACTION: action,
        keys.INTENT: np.array([intent], np.int64),
    }
    for cam in options.cameras:
        frame[camera_key(cam)] = _image(rec, cam, options.image_size, stats)
    if options.split == "val":
        trajs = [
            np.stack([p.pos_x, p.pos_y], 1) if len(p.pos_x) else np.zeros((0, 2)) for p in rec.preference_trajectories
        ]
        scores = [p.preference_score if p.HasField("preference_score") else None for p in rec.preference_trajectories]
        padded = pad_rater_trajectories([trajs], [scores])
        stats.unrated_rater_trajectories += padded.num_unrated_raters
        if not padded.kept:
            stats.frames_without_raters += 1
            return None
        frame[keys.RATER_TRAJECTORIES] = padded.trajectories[0].numpy()
        frame[keys.RATER_SCORES] = padded.scores[0].numpy()
        frame[keys.RATER_MASK] = padded.mask[0].numpy().astype(np.int64)  # padding raters count once in rewards
    return frame


def _calibrations(rec) -> dict:  # noqa: ANN001
    inv = {v: k for k, v in CAMERA_NAMES.items()}
    return {
        inv.get(c.name, str(c.name)): {
            "intrinsic": list(c.intrinsic),
            "extrinsic": list(c.extrinsic.transform),
            "width": c.width,
            "height": c.height,
        }
        for c in rec.frame.context.camera_calibrations
    }


def _write_part(
    root: Path,
    sequences: list[tuple[str, list[dict]]],
    paths: list[Path],
    options: ConvertOptions,
    *,
    stats: ConvertStats,
    cameras: dict,
) -> list[dict]:
    tmp = root.with_name(root.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    table = []
    with lerobot_writer(tmp, split_features(options), FPS) as ds:
        for seq, entries in sequences:
            names = []
            for e in entries:
                path = paths[e["shard"]]
                rec = decode_frame(read_record_at(path, e["offset"], options.verify_crc), path, e["offset"])
                if not cameras:
                    cameras.update(_calibrations(rec))
                frame = record_to_frame(rec, options, stats)
                if frame is None:
                    continue
                ds.add_frame({**frame, "task": "drive"})
                names.append(rec.frame.context.name)
            if names:
                ds.save_episode()
                table.append({"sequence_id": seq, "frame_names": names})
                stats.frames_written += len(names)
    (tmp / "meta" / "part_stats.json").write_text(json.dumps(asdict(stats)))
    (tmp / "meta" / "part_sequences.json").write_text(json.dumps(table))  # written last: marks the part done
    tmp.rename(root)
    return table


JOBS_DIR = "jobs"  # <out>.parts/jobs: where a part runner may keep its job folders (removed with the parts)
_PART = re.compile(r"^part-\d{5}$")  # the part folders the converter names (part-00000, ...)


def _ours(path: Path, names: set[str]) -> list[str]:
    """The entries of ``path`` the converter did not write (``names`` and its ``part-NNNNN`` folders are its own)."""
    if not path.exists():
        return []
    if not path.is_dir():
        return [path.name]
    return sorted(p.name for p in path.iterdir() if p.name not in names and not _PART.match(p.name))


def _merge_marker(out: Path) -> Path:
    """The file beside ``<out>.tmp`` that says the converter made it (written before the merge starts, removed
    once ``<out>.tmp`` became ``out``): a ``<out>.tmp`` without it is someone else's and is never removed."""
    return out.with_name(f".{out.name}.tmp.dial_trl")


def _refuse_foreign_paths(out: Path, parts: Path) -> None:
    """Refuse, before any work, an ``--out`` or ``<out>.tmp`` / ``<out>.parts`` holding what the converter did not
    write (it removes and replaces those paths as it goes)."""
    tmp = out.with_name(out.name + ".tmp")
    if tmp.exists() and not _merge_marker(out).exists():
        held = sorted(p.name for p in tmp.iterdir())[:5] if tmp.is_dir() else [tmp.name]
        raise FileExistsError(
            f"{tmp} (holding {', '.join(held) or 'nothing'}) was not made by the converter (no "
            f"{_merge_marker(out).name} beside it); it never removes or writes over it: choose another --out, or "
            "move it away"
        )
    checks = [
        (out, set()),  # a finished dataset was refused above: anything here is someone else's
        (parts, {"index.json", JOBS_DIR}),
        (tmp, {"data", "meta", "videos", "images"}),  # a merge an interruption left
    ]
    for path, own in checks:
        foreign = [n for n in _ours(path, own) if not (n.startswith(".") and ".tmp-" in n)]
        if foreign:
            raise FileExistsError(
                f"{path} holds files the converter did not write ({', '.join(foreign[:5])}); it never removes or "
                "writes over them: choose another --out, or move them away"
            )


@dataclass(frozen=True)
class PartTask:
    """One part of a conversion: the sequences (with their records' shards and offsets) written to ``root``."""

    root: Path
    sequences: list
    paths: list[Path]
    options: ConvertOptions


#: Writes a conversion's unfinished parts, ``runner(tasks)``, anywhere the inputs and ``<out>.parts`` are
#: reachable: e.g. as cluster jobs of a few parts each (:func:`write_parts` per job). A part is written to a
#: temporary folder and renamed when finished, so a job killed midway leaves nothing a rerun would trust.
PartRunner = Callable[[list[PartTask]], object]


def write_parts(tasks: Sequence[PartTask]) -> int:
    """Write every part of ``tasks`` not finished yet (one job's share of a conversion); returns how many it wrote."""
    written = 0
    for t in tasks:
        if not (t.root / "meta" / "part_sequences.json").exists():
            _write_part(t.root, t.sequences, t.paths, t.options, stats=ConvertStats(), cameras={})
            written += 1
    return written


def convert_wod_e2e(
    inputs: list[str | Path], out: str | Path, options: ConvertOptions, part_runner: PartRunner | None = None
) -> ConvertStats:
    """Convert shards into a LeRobot dataset at ``out`` (see module doc). Returns the counts. ``part_runner``
    writes the parts (:data:`PartRunner`; default: one after another in this process); the index and the merge
    run here."""

    paths = sorted(Path(p) for p in inputs)
    if not paths:
        raise FileNotFoundError("no input TFRecord files")
    for cam in options.cameras:
        if cam not in CAMERA_NAMES:
            raise ValueError(f"unknown camera {cam!r}; choose from {sorted(CAMERA_NAMES)}")
    out = Path(out)
    if (out / "meta" / "info.json").exists():
        raise FileExistsError(f"{out} already holds a dataset; remove it or choose another --out")
    parts = out.with_name(out.name + ".parts")
    _refuse_foreign_paths(out, parts)
    created = not parts.exists()
    parts.mkdir(parents=True, exist_ok=True)
    try:
        return _convert(paths, out, parts, options, part_runner)
    except InputsChanged:  # what was made is of inputs that no longer hold it: nothing is worth keeping
        _discard(out, parts)
        raise
    except BaseException:  # interrupted or failed: finished parts stay for a rerun, an empty folder does not
        if created and parts.is_dir() and not any(parts.iterdir()):
            parts.rmdir()
        raise


def _discard(out: Path, parts: Path) -> None:
    """Remove what this conversion wrote: ``<out>.tmp`` (the converter's when its marker is there), the index, the
    parts and their temporaries, and ``<out>.parts`` once empty (anything else in it was refused before the work
    began)."""
    tmp = out.with_name(out.name + ".tmp")
    if _merge_marker(out).exists():
        shutil.rmtree(tmp, ignore_errors=True)
        _merge_marker(out).unlink(missing_ok=True)
    if parts.is_dir():
        for p in parts.iterdir():
            if p.name in ("index.json", JOBS_DIR) or _PART.match(p.name) or p.name.startswith(".index.json.tmp-"):
                shutil.rmtree(p) if p.is_dir() else p.unlink()
            elif p.is_dir() and p.name.endswith(".tmp") and _PART.match(p.name[: -len(".tmp")]):
                shutil.rmtree(p)  # a part being written (_write_part's temporary)
        if not any(parts.iterdir()):
            parts.rmdir()


def _record_index(paths: list[Path], parts: Path, key: dict, options: ConvertOptions) -> list[dict]:
    """The index of every record of ``paths`` (shard, offset, sequence, time, frame), read back from
    ``parts/index.json`` when it was made from these inputs and options (``key``), else built and saved there; a
    parts folder made from other inputs is emptied of our entries first. Inputs that change while they are indexed
    are refused (:func:`check_unchanged`)."""
    index_file = parts / "index.json"
    if index_file.exists():
        try:
            saved = json.loads(index_file.read_text())
        except json.JSONDecodeError:
            saved = None
        if isinstance(saved, dict) and saved.get("inputs") == key:
            return saved["records"]
        # made from other inputs or options (or an older layout): start over, removing only our entries
        print(f"[convert] {parts} was made from other inputs or options; starting over")
        for p in parts.iterdir():  # only what it wrote: anything else was refused above
            if p.name == "index.json" or _PART.match(p.name):
                shutil.rmtree(p) if p.is_dir() else p.unlink()
    try:
        index = build_index(paths, options.verify_crc)
    except TFRecordError:
        check_unchanged(paths, key, options)  # a record cut off because the shard is still growing
        raise
    check_unchanged(paths, key, options)
    tmp_index = index_file.with_name(f".index.json.tmp-{os.getpid()}")
    tmp_index.write_text(json.dumps({"inputs": key, "records": index}))
    os.replace(tmp_index, index_file)
    return index


def _convert(
    paths: list[Path], out: Path, parts: Path, options: ConvertOptions, part_runner: PartRunner | None
) -> ConvertStats:
    from tqdm import tqdm

    stats = ConvertStats()
    key = inputs_key(paths, options)
    index = _record_index(paths, parts, key, options)
    if not index:
        raise ValueError(f"the inputs hold no records: {', '.join(map(str, paths))}")
    stats.records = len(index)
    by_seq: dict[str, list[dict]] = defaultdict(list)
    for e in index:
        by_seq[e["sequence"]].append(e)
    ordered = [(s, sorted(v, key=lambda e: (e["t"], e["frame"]))) for s, v in sorted(by_seq.items())]
    stats.sequences = len(ordered)
    chunks = [ordered[i : i + options.sequences_per_part] for i in range(0, len(ordered), options.sequences_per_part)]
    cameras: dict = {}
    tables = []
    tasks = [
        PartTask(parts / f"part-{i:05d}", chunk, paths, options)
        for i, chunk in enumerate(chunks)
        if not (parts / f"part-{i:05d}" / "meta" / "part_sequences.json").exists()  # not finished before
    ]
    if part_runner is not None and tasks:
        part_runner(tasks)
    for task in tqdm(tasks if part_runner is None else [], desc=f"convert {options.split}", unit="part"):
        _write_part(task.root, task.sequences, paths, options, stats=ConvertStats(), cameras=cameras)
    for i in range(len(chunks)):
        part = parts / f"part-{i:05d}"
        if not (part / "meta" / "part_sequences.json").exists():
            raise RuntimeError(f"{part} was not written (the part runner returned without it)")
        tables.append(json.loads((part / "meta" / "part_sequences.json").read_text()))
        done_stats = json.loads((part / "meta" / "part_stats.json").read_text())
        for k in ("frames_without_raters", "unrated_rater_trajectories", "missing_camera_images"):
            setattr(stats, k, getattr(stats, k) + done_stats[k])
    done = [(parts / f"part-{i:05d}", t) for i, t in enumerate(tables) if t]
    if not done:
        raise ValueError("no frame survived conversion (all raters unrated?)")
    tmp = out.with_name(out.name + ".tmp")
    _merge_marker(out).write_text("made by dial_trl.wod.convert; removed when the merge is renamed into place\n")
    shutil.rmtree(tmp, ignore_errors=True)  # ours (the marker was there, or there was none): an interrupted merge
    _merge_parts([p for p, _ in done], tmp, options)
    seqs = [r for _, t in done for r in t]
    (tmp / "meta" / SEQUENCES_FILE).write_text(
        json.dumps(
            [
                {
                    "episode_index": i,
                    "sequence_id": r["sequence_id"],
                    "scenario": "wod_e2e",
                    "frame_names": r["frame_names"],
                }
                for i, r in enumerate(seqs)
            ]
        )
    )
    if not cameras:
        first = E2EDFrame.FromString(read_record_at(paths[index[0]["shard"]], index[0]["offset"], False))
        cameras = _calibrations(first)
    (tmp / "meta" / CAMERAS_FILE).write_text(json.dumps(cameras, indent=1))
    stats.frames_written = sum(len(r["frame_names"]) for r in seqs)
    write_card(tmp, options, stats)
    check_unchanged(paths, key, options)  # the frames were read by offset after indexing
    tmp.rename(out)
    _merge_marker(out).unlink(missing_ok=True)
    shutil.rmtree(parts)
    return stats


def _merge_parts(parts: list[Path], root: Path, options: ConvertOptions) -> None:
    """Stream the frames of finished parts, episode by episode, into one LeRobot dataset at ``root``."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    feats = split_features(options)
    with lerobot_writer(root, feats, FPS) as out:
        for part in parts:
            src = LeRobotDataset(repo_id=f"local/{part.name}", root=part, video_backend="pyav")
            episodes = src.hf_dataset["episode_index"]
            for i in range(len(src)):
                item = src[i]
                frame = {"task": "drive"}
                for k, spec in feats.items():
                    v = item[k]
                    if spec["dtype"] == "image":
                        frame[k] = (v.permute(1, 2, 0) * 255).round().to(torch.uint8).numpy()
                    else:
                        frame[k] = v.numpy().astype(spec["dtype"]).reshape(spec["shape"])
                out.add_frame(frame)
                if i + 1 == len(src) or int(episodes[i + 1]) != int(episodes[i]):
                    out.save_episode()


def write_card(root: Path, options: ConvertOptions, stats: ConvertStats) -> None:
    tags = ["driving", "waymo", "wod-e2e", "trajectory-prediction"]
    # converted data stays under the Waymo Open Dataset's own license terms
    card = card_front_matter(tags, dataset=True, license="other", license_name="waymo-open-dataset-license")
    (root / "README.md").write_text(
        card
        + f"""# WOD-E2E {options.split} (converted by dial_trl)

Converted with `python tools/convert_wod_e2e.py` from WOD-E2E TFRecords into the embedded benchmark's schema
(`dial_trl/keys.py`); see `dial_trl/wod/convert.py` for the field mapping. Options: `{json.dumps(asdict(options))}`.

| count | value |
|---|---|
| records read | {stats.records} |
| sequences (episodes) | {stats.sequences} |
| frames written | {stats.frames_written} |
| frames dropped: no rated rater trajectory (val) | {stats.frames_without_raters} |
| rater trajectories dropped: unrated (score -1 or missing) | {stats.unrated_rater_trajectories} |
| camera images missing (written as black) | {stats.missing_camera_images} |

Camera calibrations: `meta/{CAMERAS_FILE}`. Sequence ids and original frame names per episode:
`meta/{SEQUENCES_FILE}`.
"""
    )


def write_benchmark_meta(root: str | Path, train_dir: str = "train", pool_dir: str = "val") -> Path:
    """Make ``root`` (holding converted ``train_dir`` and ``pool_dir``) loadable by :func:`load_benchmark`."""
    import hashlib

    root = Path(root)
    # The content hash identifies the converted data (checkpoints record it; GRPO and resumes verify it): the
    # LeRobot metadata and the episode tables of both splits, which change with any other input or option.
    h = hashlib.sha256()
    for split in (train_dir, pool_dir):
        for name in ("info.json", SEQUENCES_FILE, "stats.json"):
            f = root / split / "meta" / name
            h.update(name.encode() + (f.read_bytes() if f.exists() else b"-"))
    meta = {
        "layout_version": LAYOUT_VERSION,
        "kind": "wod_e2e",
        "train_dir": train_dir,
        "pool_dir": pool_dir,
        "content_hash": "wod-" + h.hexdigest()[:16],
        "config": {},
        # every data file's sha256, as the embedded builds record theirs: a loader that verifies (training,
        # resuming, evaluating) refuses files edited after the conversion
        "files": file_manifest(root, (train_dir, pool_dir)),
    }
    path = root / META_FILE
    tmp = path.with_name(path.name + f".tmp-{os.getpid()}")
    tmp.write_text(json.dumps(meta, indent=1))
    os.replace(tmp, path)
    return path
