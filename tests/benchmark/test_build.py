"""The embedded benchmark: schema round-trip through LeRobot, labels, raters, determinism, build safety."""

import json
import shutil

import pytest
import torch

from dial_trl import keys
from dial_trl.benchmark.build import PRESETS, BuildConfig, BuildError, build_benchmark, make_tasks
from dial_trl.data import DatasetError, load_benchmark, load_frames
from dial_trl.intents import label_intents
from dial_trl.runtime.datasets import ensure_benchmark


def test_lerobot_items_have_the_public_schema(smoke_benchmark):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset(repo_id="local/rfs_pool", root=smoke_benchmark / "rfs_pool", video_backend="pyav")
    item = ds[0]
    assert item[keys.STATE].shape == (16, 6) and item[keys.STATE].dtype == torch.float32
    assert item[keys.ACTION].shape == (20, 2)
    assert item[keys.BEV].shape == (3, 64, 64) and 0.0 <= float(item[keys.BEV].min()) <= 1.0
    assert item[keys.RATER_TRAJECTORIES].shape == (3, 20, 2) and item[keys.RATER_SCORES].shape == (3,)
    assert item[keys.ROUTE].dtype == torch.int64 and item["task"] == "drive"
    assert ds.num_episodes == PRESETS["smoke"].num_pool_sequences


def test_loaded_tables_match_keys_shapes_and_sequence_ids(smoke_benchmark):
    bench = load_benchmark(smoke_benchmark)
    tr, pool = bench.train.frames, bench.pool.frames
    n = tr.batch_size[0]
    assert tr[keys.INIT_SPEED].shape == (n, 1) and tr[keys.INTENT].shape == (n, 1)
    assert tr[keys.BEV].dtype == torch.uint8 and tr[keys.BEV].shape == (n, 3, 64, 64)
    ids = bench.train.frame_sequence_ids()
    assert len(ids) == n and len(set(ids)) == PRESETS["smoke"].num_train_sequences
    assert all(i.split("-")[0] in {"hw", "mg", "tw", "ix", "rb", "ut"} for i in ids)
    assert pool.batch_size[0] == PRESETS["smoke"].num_pool_sequences
    assert ((pool[keys.RATER_SCORES] >= 0) & (pool[keys.RATER_SCORES] <= 10)).all()


def test_stored_intents_are_the_labeler_of_the_logged_future(smoke_benchmark):
    tr = load_frames(smoke_benchmark / "train", image_keys=()).frames
    again = label_intents(tr[keys.ACTION], tr[keys.INIT_SPEED].reshape(-1))
    assert torch.equal(again, tr[keys.INTENT].reshape(-1))


def test_state_is_in_the_ego_frame_at_t0(smoke_benchmark):
    tr = load_frames(smoke_benchmark / "train", image_keys=()).frames
    last = tr[keys.STATE][:, -1]
    assert torch.allclose(last[:, :2], torch.zeros_like(last[:, :2]), atol=1e-4)  # origin at t = 0
    assert (last[:, 2] >= -1e-3).all()  # moving forward (+x) or stopped at t = 0
    assert torch.allclose(last[:, 2:4].norm(dim=-1), tr[keys.INIT_SPEED].reshape(-1), atol=1e-4)
    # the future starts where the speed says: first waypoint ~ 0.25 s * v ahead
    first = tr[keys.ACTION][:, 0, 0]
    assert torch.allclose(first, 0.25 * last[:, 2], atol=1.0)


def test_rater_trajectories_start_near_the_ego(smoke_benchmark):
    pool = load_frames(smoke_benchmark / "rfs_pool", image_keys=()).frames
    v = pool[keys.INIT_SPEED].reshape(-1, 1)
    first = pool[keys.RATER_TRAJECTORIES][:, :, 0].norm(dim=-1)
    assert (first <= 0.25 * v * 1.5 + 1.0).all()


def test_task_assignment_is_deterministic_and_disjoint():
    cfg = BuildConfig(num_train_sequences=20, num_pool_sequences=20)
    t1, p1 = make_tasks(cfg)
    t2, p2 = make_tasks(cfg)
    assert [t.sequence_id for t in t1] == [t.sequence_id for t in t2]
    assert {t.seed for t in t1}.isdisjoint({t.seed for t in p1})
    assert len({t.sequence_id for t in t1 + p1}) == 40


def test_existing_build_is_reused_and_never_silently_overwritten(smoke_benchmark):
    stamp = (smoke_benchmark / "benchmark.json").stat().st_mtime
    assert build_benchmark(smoke_benchmark, PRESETS["smoke"]) == smoke_benchmark
    assert (smoke_benchmark / "benchmark.json").stat().st_mtime == stamp
    other = BuildConfig(num_train_sequences=1, num_pool_sequences=1, seed=99)
    with pytest.raises(BuildError, match="--overwrite"):
        build_benchmark(smoke_benchmark, other)


def test_missing_and_corrupt_datasets_are_clear_errors(tmp_path, smoke_benchmark):
    with pytest.raises(DatasetError, match="build_dataset.py"):
        load_benchmark(tmp_path / "nothing")
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "benchmark.json").write_text("{not json")
    with pytest.raises(DatasetError, match="corrupt"):
        load_benchmark(broken)
    meta = json.loads((smoke_benchmark / "benchmark.json").read_text())
    stale = tmp_path / "stale"
    stale.mkdir()
    (stale / "benchmark.json").write_text(json.dumps({**meta, "layout_version": -1}))
    with pytest.raises(DatasetError, match="version -1"):  # another layout: no reader of this version loads it
        load_benchmark(stale)
    (stale / "benchmark.json").write_text(json.dumps({**meta, "benchmark_version": -1}))
    for split in ("train", "rfs_pool"):
        shutil.copytree(smoke_benchmark / split, stale / split)
    load_benchmark(stale)  # same layout: it loads...
    with pytest.raises(DatasetError, match="benchmark version -1"):  # ...but a recipe never uses an older build
        ensure_benchmark(stale, build_missing=False)


def test_interrupted_build_leaves_nothing_loadable(tmp_path, monkeypatch):
    import dial_trl.benchmark.build as build

    calls = {"n": 0}
    real = build.make_sequence

    def flaky(task):
        calls["n"] += 1
        if calls["n"] > 2:
            raise KeyboardInterrupt
        return real(task)

    monkeypatch.setattr(build, "make_sequence", flaky)
    out = tmp_path / "bench"
    with pytest.raises(KeyboardInterrupt):
        build_benchmark(out, BuildConfig(num_train_sequences=4, num_pool_sequences=2, frame_every_s=1.0), workers=1)
    assert not out.exists()
    assert not list(tmp_path.glob(".bench.building-*"))
    with pytest.raises(DatasetError):
        load_benchmark(out)


@pytest.mark.slow
def test_counterfactual_demonstrations_are_other_maneuvers_from_the_same_states(tmp_path, smoke_benchmark):
    import dataclasses
    import hashlib
    from importlib.metadata import version

    from dial_trl.benchmark.build import BENCHMARK_VERSION, SIMULATOR_EQUIVALENT

    # the options leave every build without them hashing exactly as before they existed (counterfactuals, the
    # long tail's pool mix, the test split)
    plain = dataclasses.asdict(PRESETS["smoke"])
    del plain["counterfactuals"], plain["counterfactual_min_score"], plain["pool_scenario_weights"]
    del plain["pool_test_sequences"]
    simulator = SIMULATOR_EQUIVALENT.get(version("highway-env"), version("highway-env"))
    blob = json.dumps({"version": BENCHMARK_VERSION, "highway_env": simulator, **plain}, sort_keys=True)
    assert PRESETS["smoke"].content_hash() == hashlib.sha256(blob.encode()).hexdigest()[:16]
    assert PRESETS["smoke-cf"].content_hash() != PRESETS["smoke"].content_hash()

    bench = load_benchmark(build_benchmark(tmp_path / "cf", PRESETS["smoke-cf"], workers=2))
    smoke = load_benchmark(smoke_benchmark)
    assert smoke.counterfactual is None and bench.counterfactual is not None
    assert torch.equal(bench.pool.frames[keys.ACTION], smoke.pool.frames[keys.ACTION])  # the same scenes
    assert torch.equal(bench.train.frames[keys.ACTION], smoke.train.frames[keys.ACTION])
    meta = json.loads((tmp_path / "cf" / "benchmark.json").read_text())
    first = {}  # sequence id -> index of its first training frame
    for row in meta["sequences"]["train"]:
        first[row["sequence_id"]] = sum(r["num_frames"] for r in meta["sequences"]["train"][: row["episode_index"]])
    demos, n = bench.counterfactual.frames, 0
    for row in meta["sequences"]["train_counterfactual"]:
        for d in row["demonstrations"]:
            src = bench.train.frames[first[row["sequence_id"]] + d["frame"]]
            demo = demos[n]
            assert torch.equal(demo[keys.STATE], src[keys.STATE]) and torch.equal(demo[keys.BEV], src[keys.BEV])
            assert int(demo[keys.INTENT]) == d["intent"] != int(src[keys.INTENT]) and d["score"] >= 7.0
            assert int(label_intents(demo[keys.ACTION][None], demo[keys.INIT_SPEED])) == d["intent"]
            n += 1
    assert n == demos.batch_size[0] > 0


def test_two_processes_building_the_same_directory_build_it_once(tmp_path):
    """Two trainings that start together on a missing dataset (``report.py --jobs 2`` on a fresh clone) must not
    both build it: the second used to rename its build over the first's while the first was reading it."""
    import subprocess
    import sys
    import time

    out, go = tmp_path / "bench", tmp_path / "go"
    script = (
        "import sys, time, pathlib\n"
        "from dial_trl.benchmark.build import BuildConfig, build_benchmark\n"
        "from dial_trl.data import load_benchmark\n"
        "go = pathlib.Path(sys.argv[2])\n"
        "pathlib.Path(sys.argv[3]).touch()\n"
        "stop = time.monotonic() + 300\n"
        "while not go.exists() and time.monotonic() < stop: time.sleep(0.01)\n"
        "out = build_benchmark(sys.argv[1], BuildConfig(num_train_sequences=3, num_pool_sequences=2, "
        "frame_every_s=1.0), workers=1)\n"
        "print('loaded', len(load_benchmark(out).pool.sequence_ids))\n"
    )
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", script, str(out), str(go), str(tmp_path / f"ready{i}")],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        for i in range(2)
    ]
    try:
        deadline = time.monotonic() + 120
        while not all((tmp_path / f"ready{i}").exists() for i in range(2)) and time.monotonic() < deadline:
            time.sleep(0.05)  # both imported and waiting at the start line
        go.touch()
        logs = [p.communicate(timeout=300)[0] for p in procs]
    finally:  # never leave a builder behind (waiting at the start line) when the test fails
        for p in procs:
            p.kill()
    assert [p.returncode for p in procs] == [0, 0], logs
    assert all("loaded 2" in log for log in logs), logs
    reused = [("already holds this build" in log) for log in logs]
    assert sorted(reused) == [False, True], logs  # one built it, the other waited and reused that build
    assert not list(tmp_path.glob(".bench.building-*"))


def test_the_datasets_carry_lerobot_metadata_a_hub_user_expects(smoke_benchmark):
    """robot_type, a name for every dim of every feature, and a card with YAML front matter (license, tags, and the
    parquet files as the default config)."""
    import json

    import yaml

    from dial_trl import keys

    for split in ("train", "rfs_pool"):
        info = json.loads((smoke_benchmark / split / "meta" / "info.json").read_text())
        assert info["robot_type"] == "ego_car"
        for name, spec in info["features"].items():
            if name in (keys.STATE, keys.ACTION, keys.INTENT, keys.RATER_TRAJECTORIES, keys.BEV):
                assert spec["names"] is not None and len(spec["names"]) == len(spec["shape"]), name
        card = (smoke_benchmark / split / "README.md").read_text()
        assert card.startswith("---\n")
        front = yaml.safe_load(card.split("---\n")[1])
        assert front["license"] == "apache-2.0" and {"LeRobot", "driving", "highway-env"} <= set(front["tags"])
        assert front["configs"] == [{"config_name": "default", "data_files": "data/*/*.parquet"}]
