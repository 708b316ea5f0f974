"""Our datasets as LeRobot sees them: timestamps agree with fps, so delta_timestamps reach the
intended frames; any LeRobot dataset with our feature schema loads."""

import json
import shutil
from pathlib import Path

import pytest
import torch

from dial_trl import keys
from dial_trl.data import SEQUENCES_FILE, DatasetError, load_frames

ROOT_DOCS = Path(__file__).resolve().parents[1] / "docs"


def test_timestamps_follow_the_frame_rate_and_delta_timestamps_land_on_the_next_frame(smoke_benchmark):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    meta = json.loads((smoke_benchmark / "benchmark.json").read_text())
    every = meta["config"]["frame_every_s"]
    info = json.loads((smoke_benchmark / "train" / "meta" / "info.json").read_text())
    assert info["fps"] == round(1 / every) == meta["fps"]
    root = smoke_benchmark / "train"
    ds = LeRobotDataset(
        repo_id="local/train", root=root, video_backend="pyav", delta_timestamps={keys.ACTION: [0.0, every]}
    )
    table = ds.hf_dataset.with_format("torch")[:]
    seq = meta["sequences"]["train"][0]
    sim = torch.tensor(seq["frame_times_s"])  # the simulator's own clock for the frames of episode 0
    ts = table["timestamp"][table["episode_index"] == 0]
    assert torch.allclose(ts - ts[0], sim - sim[0], atol=1e-4)  # seconds mean seconds
    item = ds[0]  # frame 0 of episode 0 with the action one frame step (``every`` seconds) later
    assert torch.equal(item[keys.ACTION][1], table[keys.ACTION][1])
    assert torch.equal(item[keys.ACTION][0], table[keys.ACTION][0])


def test_a_plain_lerobot_dataset_with_our_features_loads(smoke_benchmark, tmp_path):
    plain = tmp_path / "plain"
    shutil.copytree(smoke_benchmark / "train", plain)
    (plain / "meta" / SEQUENCES_FILE).unlink()
    table = load_frames(plain)
    n_eps = int(table.frames[keys.EPISODE_INDEX].max()) + 1
    assert table.sequence_ids == [f"episode_{e:06d}" for e in range(n_eps)]
    info = json.loads((plain / "meta" / "info.json").read_text())
    del info["features"][keys.ROUTE]
    (plain / "meta" / "info.json").write_text(json.dumps(info))
    with pytest.raises(DatasetError, match=r"lacks the schema features \['observation.route'\]"):
        load_frames(plain)


def test_lerobot_delete_episodes_limitation_is_as_documented(smoke_benchmark, tmp_path):
    """docs/lerobot.md says LeRobot 0.6.1's episode tools fail on our multi-dimensional features. If this test
    fails, LeRobot fixed it: update the table in docs/lerobot.md (and drop this test)."""
    from lerobot.datasets.dataset_tools import delete_episodes
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset(repo_id="local/train", root=smoke_benchmark / "train", video_backend="pyav")
    with pytest.raises(AttributeError, match="PandasArrayExtensionDtype"):
        delete_episodes(ds, [0], output_dir=tmp_path / "edited", repo_id="local/edited")
    assert "PandasArrayExtensionDtype" in (ROOT_DOCS / "lerobot.md").read_text()
