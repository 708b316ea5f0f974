"""Fault injection and bad input for benchmark builds: overwrites that cannot destroy, builds that do not depend on the
machine setup, damaged and stale builds, a full disk. Each case once failed silently or destructively."""

import gc
import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from dial_trl import keys
from dial_trl.benchmark import build as build_mod
from dial_trl.benchmark.build import (
    PRESETS,
    BuildError,
    build_benchmark,
    build_lock,
    make_tasks,
    protected_path,
    remove_stale_build_dirs,
)
from dial_trl.data import META_FILE, DatasetError, features, lerobot_writer, load_benchmark

ROOT = Path(__file__).resolve().parents[2]


def fake_build(d: Path) -> Path:
    """A directory that looks like one of our builds (benchmark.json + dataset dirs), without building."""
    (d / "train").mkdir(parents=True)
    (d / META_FILE).write_text(json.dumps({"benchmark_version": 3, "content_hash": "0" * 16}))
    return d


def dead_pid() -> int:
    p = subprocess.Popen(["true"])
    p.wait()
    return p.pid


def test_overwrite_never_replaces_a_foreign_folder(tmp_path):
    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "thesis.tex").write_text("years of work")
    with pytest.raises(BuildError, match="not a benchmark build"):
        build_benchmark(foreign, PRESETS["smoke"], overwrite=True)
    assert (foreign / "thesis.tex").read_text() == "years of work"
    # one of our builds with a user's file added is foreign too
    build = fake_build(tmp_path / "ours")
    (build / "notes.txt").write_text("keep")
    with pytest.raises(BuildError, match="not a benchmark build"):
        build_benchmark(build, PRESETS["smoke"], overwrite=True)
    assert (build / "notes.txt").exists()


def test_overwrite_never_replaces_the_working_directory_or_the_checkout(tmp_path, monkeypatch):
    fake = fake_build(tmp_path / "bench")
    monkeypatch.chdir(fake / "train")
    assert "working directory" in protected_path(fake.resolve())
    with pytest.raises(BuildError, match="working directory"):
        build_benchmark(fake, PRESETS["smoke"], overwrite=True)
    assert (fake / META_FILE).exists()
    assert "source tree" in protected_path(ROOT) or "working directory" in protected_path(ROOT)
    monkeypatch.chdir(tmp_path)
    with pytest.raises(BuildError):  # the checkout is not a build either
        build_benchmark(ROOT, PRESETS["smoke"], overwrite=True)
    assert (ROOT / "pyproject.toml").exists()


def test_messages_never_suggest_building_over_a_non_empty_folder(tmp_path):
    (tmp_path / "code.py").write_text("x = 1")
    with pytest.raises(DatasetError) as err:
        load_benchmark(tmp_path)
    assert f"--out {tmp_path}" not in str(err.value) and "not a benchmark directory" in str(err.value)
    with pytest.raises(DatasetError, match="build_dataset.py"):  # an empty or missing place may be built into
        load_benchmark(tmp_path / "new")


def test_a_sequence_does_not_depend_on_what_the_process_simulated_before():
    from dial_trl.benchmark.episodes import make_sequence

    train, pool = make_tasks(PRESETS["smoke"])
    inter = next(t for t in train if t.scenario == "intersection")
    other = next(t for t in pool if t.scenario == "roundabout")

    def digest(seq):
        return [np.concatenate([np.ravel(v).astype(np.float64) for _, v in sorted(f.items())]) for f in seq.frames]

    alone = digest(make_sequence(other))
    make_sequence(inter)  # highway-env's intersection env writes IDM constants onto the vehicle classes
    after = digest(make_sequence(other))
    assert all(np.array_equal(a, b) for a, b in zip(alone, after, strict=True))


@pytest.mark.slow
def test_build_content_is_the_same_for_any_number_of_workers(tmp_path):
    from dial_trl.benchmark.build import _run_tasks

    train, pool = make_tasks(PRESETS["smoke"])
    tasks = [next(t for t in train if t.scenario == "intersection"), *pool[:2]]
    one = [s.frames for s in _run_tasks(tasks, 1, "1 worker")]
    two = [s.frames for s in _run_tasks(tasks, 2, "2 workers")]
    for a, b in zip(one, two, strict=True):
        for fa, fb in zip(a, b, strict=True):
            assert all(np.array_equal(fa[k], fb[k]) for k in fa)


def test_content_hash_covers_config_version_and_simulator(monkeypatch):
    h = PRESETS["smoke"].content_hash()
    monkeypatch.setattr(build_mod, "BENCHMARK_VERSION", 999)
    assert PRESETS["smoke"].content_hash() != h
    monkeypatch.undo()
    import importlib.metadata as md

    real = md.version
    monkeypatch.setattr(md, "version", lambda name: "0.0" if name == "highway-env" else real(name))
    assert PRESETS["smoke"].content_hash() != h


def test_a_damaged_build_is_rebuilt_not_reused(smoke_benchmark, tmp_path):
    copy = tmp_path / "copy"
    shutil.copytree(smoke_benchmark, copy)
    victim = sorted((copy / "rfs_pool" / "data").rglob("*.parquet"))[0]
    victim.write_bytes(victim.read_bytes()[:100])
    meta = json.loads((copy / META_FILE).read_text())
    assert not build_mod.build_is_intact(copy, meta)
    assert build_mod.build_is_intact(smoke_benchmark, json.loads((smoke_benchmark / META_FILE).read_text()))


def test_stale_build_dirs_of_dead_builds_are_removed(tmp_path):
    out = tmp_path / "bench"
    holder = subprocess.Popen(["sleep", "30"])
    try:
        dead = tmp_path / f".bench.building-{dead_pid()}"
        live = tmp_path / f".bench.building-{holder.pid}"  # another build still running
        dead.mkdir()
        live.mkdir()
        remove_stale_build_dirs(out)
        assert not dead.exists() and live.exists()
    finally:
        holder.kill()
        holder.wait()


def test_disk_full_during_a_build_says_so_and_leaves_nothing(tmp_path, monkeypatch):
    import errno

    def full(root, *a, **k):
        (root / "data").mkdir(parents=True)
        (root / "data" / "file-000.parquet").write_bytes(b"partial")
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(build_mod, "_write", full)
    out = tmp_path / "bench"
    with pytest.raises(BuildError, match="disk full"):
        build_benchmark(out, build_mod.BuildConfig(num_train_sequences=1, num_pool_sequences=1), workers=1)
    assert list(tmp_path.iterdir()) == []  # nothing of the build, nor the lock builders of it take turns on


def test_lerobot_writer_cleans_up_completely_on_disk_full(tmp_path):
    import errno

    root = tmp_path / "ds"
    frame = {
        k: np.zeros(spec["shape"], dtype=np.uint8 if spec["dtype"] == "image" else spec["dtype"])
        for k, spec in features({keys.BEV: (64, 64)}, labelled=False).items()
    }
    with (
        pytest.raises(OSError, match="No space"),
        lerobot_writer(root, features({keys.BEV: (64, 64)}, labelled=False), 2) as ds,
    ):
        ds.add_frame({**frame, "task": "drive"})
        raise OSError(errno.ENOSPC, "No space left on device")
    gc.collect()
    assert not root.exists()


@pytest.mark.slow
def test_long_tail_sequences_are_the_same_for_any_number_of_workers():
    """The rare events draw from their own seeded stream and run after the class-default reset: a sequence of
    each event is the same frame for frame, with the same raters and event record, in one or two workers."""
    from dial_trl.benchmark.build import _run_tasks
    from dial_trl.benchmark.episodes import SequenceTask

    tasks = [SequenceTask(f"x-{k}", f"lt_{k}", 7, labelled=True) for k in ("stalled", "lead_brake", "cut_in")]
    tasks.insert(1, SequenceTask("x-ix", "intersection", 3, labelled=False, frame_every_s=1.0))  # leaks if unreset
    one = list(_run_tasks(tasks, 1, "1 worker"))
    two = list(_run_tasks(tasks, 2, "2 workers"))
    for a, b in zip(one, two, strict=True):
        assert a.style == b.style and a.raters == b.raters
        for fa, fb in zip(a.frames, b.frames, strict=True):
            assert all(np.array_equal(fa[k], fb[k]) for k in fa)


@pytest.mark.parametrize(
    "argv,what",
    [
        (["--train_sequences", "0"], "--train_sequences 0: must be >= 1"),
        (["--train_sequences", "-5"], "--train_sequences -5: must be >= 1"),
        (["--pool_sequences", "1"], "--pool_sequences 1: must be >= 2"),
        (["--workers", "0"], "--workers 0: must be >= 1"),
        (["--workers", "-1"], "--workers -1: must be >= 1"),
        (["--properties", "."], "is not a benchmark build"),
    ],
)
def test_build_tool_refuses_impossible_sizes_in_one_line(tmp_path, argv, what):
    """`--train_sequences 0` went on to LeRobot, which tried the hub; `--workers 0`, `-1` and `--properties` on a
    non-build ended in tracebacks."""
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    out = subprocess.run(
        [sys.executable, "tools/build_dataset.py", "--preset", "smoke", "--out", str(tmp_path / "b"), *argv],
        cwd=root,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 2, out.stderr[-2000:]
    assert what in out.stderr and "Traceback" not in out.stderr
    assert not (tmp_path / "b").exists()


def test_a_refused_build_leaves_nothing_beside_its_output(tmp_path):
    """``--out`` naming a user's file is refused, and the folder holds the user's file only (a ``.afile.lock`` was
    left before)."""
    (tmp_path / "afile").write_text("mine")
    with pytest.raises(BuildError, match="is not a benchmark build"):
        build_benchmark(tmp_path / "afile", PRESETS["smoke"], workers=1)
    assert [p.name for p in tmp_path.iterdir()] == ["afile"]


def test_the_build_lock_is_removed_and_still_serialises_builders(tmp_path):
    """A holds the lock; B waits on the file; A removes it and releases; B must then hold a lock on the file the
    path names (a third builder is kept out), not on the removed one."""
    import fcntl
    import threading

    out = tmp_path / "bench"
    b_holds, b_may_go, order = threading.Event(), threading.Event(), []

    def second() -> None:
        with build_lock(out):
            order.append("B")
            b_holds.set()
            b_may_go.wait(10)

    with build_lock(out):
        order.append("A")
        waiter = threading.Thread(target=second)
        waiter.start()
        assert not b_holds.wait(0.3)  # B waits while A holds it
    assert b_holds.wait(10) and order == ["A", "B"]
    with open(tmp_path / ".bench.lock", "a") as third, pytest.raises(BlockingIOError):
        fcntl.flock(third, fcntl.LOCK_EX | fcntl.LOCK_NB)
    b_may_go.set()
    waiter.join(10)
    assert list(tmp_path.iterdir()) == []
