"""Fault injection and bad input for dataset loading: bad values, empty, corrupt and foreign datasets are named."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dial_trl import keys
from dial_trl.data import SEQUENCES_FILE, DatasetError, features, lerobot_writer, load_frames
from dial_trl.wod.synthetic import straight


def write_frames(root: Path, frames: list[dict], labelled: bool = True, seq: str = "s-0") -> Path:
    with lerobot_writer(root, features({keys.BEV: (64, 64)}, labelled=labelled), 2) as ds:
        for fr in frames:
            ds.add_frame({**fr, "task": "drive"})
        ds.save_episode()
    (root / "meta" / SEQUENCES_FILE).write_text(json.dumps([{"episode_index": 0, "sequence_id": seq}]))
    return root


def good_frame(labelled: bool = True) -> dict:
    f = {
        keys.STATE: np.zeros((16, 6), np.float32),
        keys.INIT_SPEED: np.array([5.0], np.float32),
        keys.ROUTE: np.array([1]),
        keys.BEV: np.zeros((64, 64, 3), np.uint8),
        keys.ACTION: straight(5.0).astype(np.float32),
        keys.INTENT: np.array([0]),
    }
    if labelled:
        f[keys.RATER_TRAJECTORIES] = np.stack([straight(5.0)] * 3).astype(np.float32)
        f[keys.RATER_SCORES] = np.array([9.0, 5.0, 5.0], np.float32)
    return f


@pytest.mark.parametrize(
    "key,value,what",
    [
        (keys.STATE, float("nan"), "NaN or inf"),
        (keys.ACTION, float("inf"), "NaN or inf"),
        (keys.RATER_SCORES, float("nan"), "NaN or inf"),
        (keys.RATER_SCORES, 11.0, r"outside \{-1\} U \[0, 10\]"),
    ],
)
def test_bad_values_are_named_with_file_feature_frame_and_sequence(tmp_path, key, value, what):
    frames = [good_frame() for _ in range(3)]
    frames[2][key] = frames[2][key].copy()
    frames[2][key].reshape(-1)[0] = value
    root = write_frames(tmp_path / "ds", frames, seq="seq-XYZ")
    with pytest.raises(DatasetError) as err:
        load_frames(root)
    msg = str(err.value)
    assert f"{key!r}" in msg and "frame 2" in msg and "seq-XYZ" in msg and ".parquet" in msg
    assert __import__("re").search(what, msg)


def test_empty_corrupt_foreign_version_and_unknown_image_keys_are_one_line_errors(tmp_path, smoke_benchmark):
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="no LeRobot dataset"):
        load_frames(tmp_path / "empty")
    with pytest.raises(DatasetError, match=r"no image feature \['observation.images.front'\].*observation.images.bev"):
        load_frames(smoke_benchmark / "train", ("observation.images.front",))
    corrupt = tmp_path / "corrupt"
    shutil.copytree(smoke_benchmark / "rfs_pool", corrupt)
    victim = sorted((corrupt / "data").rglob("*.parquet"))[0]
    victim.write_bytes(b"PAR1garbage")
    with pytest.raises(DatasetError, match=str(victim)):
        load_frames(corrupt)
    other = tmp_path / "other"
    shutil.copytree(smoke_benchmark / "rfs_pool", other)
    info = json.loads((other / "meta" / "info.json").read_text())
    info["codebase_version"] = "v2.1"
    (other / "meta" / "info.json").write_text(json.dumps(info))
    env = {k: v for k, v in os.environ.items() if not k.startswith("HF_")}  # no offline flags: must not go online
    code = (
        f"from dial_trl.data import load_frames\ntry:\n    load_frames({str(other)!r})\n"
        "except Exception as e:\n    print(type(e).__name__, e)"
    )
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert out.stdout.startswith("DatasetError") and "'v2.1'" in out.stdout, out.stdout + out.stderr


@pytest.mark.parametrize(
    "text,what",
    [
        ("{not json", "is not readable JSON"),
        ('[{"episode": 0, "sequence_id": "s-0"}]', "must be a list of"),  # no episode_index key
        ('{"episode_index": 0, "sequence_id": "s-0"}', "must be a list of"),  # one row, not a list
        ('[{"episode_index": "0", "sequence_id": "s-0"}]', "must be a list of"),
    ],
)
def test_a_corrupt_or_keyless_sequences_file_is_named(tmp_path, text, what):
    """A damaged or key-less meta/dial_sequences.json gave a JSONDecodeError or KeyError traceback."""
    root = write_frames(tmp_path / "ds", [good_frame()])
    (root / "meta" / SEQUENCES_FILE).write_text(text)
    with pytest.raises(DatasetError, match=what) as err:
        load_frames(root)
    assert SEQUENCES_FILE in str(err.value)


def test_a_cache_write_failure_while_loading_does_not_blame_the_dataset(smoke_benchmark, monkeypatch):
    """A full disk where the reader caches (Hugging Face datasets) was reported as a corrupt dataset to delete and
    rebuild, about a good one."""
    import errno

    import lerobot.datasets.lerobot_dataset as lerobot_dataset

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device", "/cache/arrow")

    monkeypatch.setattr(lerobot_dataset, "LeRobotDataset", full)
    with pytest.raises(DatasetError) as err:
        load_frames(smoke_benchmark / "rfs_pool", image_keys=())
    assert "writing its cache failed" in str(err.value) and "Delete it" not in str(err.value)
