"""Fault injection and bad input (issue #14): each case once failed silently or destructively; here it must be
refused, named or survived. The kill-loop tests (SIGKILL at random moments, then --resume) are at the end."""

import gc
import json
import math
import os
import random
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from dial_trl import keys
from dial_trl.benchmark import build as build_mod
from dial_trl.benchmark.build import (
    PRESETS,
    BuildError,
    build_benchmark,
    make_tasks,
    protected_path,
    remove_stale_build_dirs,
)
from dial_trl.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from dial_trl.config import parse_config
from dial_trl.data import (
    META_FILE,
    SEQUENCES_FILE,
    DatasetError,
    features,
    lerobot_writer,
    load_benchmark,
    load_frames,
)
from dial_trl.envs.scene_bandit import SceneBanditEnv
from dial_trl.rewards.rfs import make_reward_fn, pad_rater_trajectories, shaped_rfs
from dial_trl.run_dir import LOCK_FILE, RunDirError, RunDirLock, check_resume
from dial_trl.training import ensure_benchmark, make_policy, nonfinite_tensors, policy_from_checkpoint
from dial_trl.wod.convert import ConvertOptions, convert_wod_e2e
from dial_trl.wod.submission import build_submission, format_num_parameters, validate_submission
from dial_trl.wod.synthetic import make_record, straight
from dial_trl.wod.tfrecord import TFRecordError, iter_records, masked_crc, write_records

ROOT = Path(__file__).resolve().parents[1]


def fake_build(d: Path) -> Path:
    """A directory that looks like one of our builds (benchmark.json + dataset dirs), without building."""
    (d / "train").mkdir(parents=True)
    (d / META_FILE).write_text(json.dumps({"benchmark_version": 3, "content_hash": "0" * 16}))
    return d


def dead_pid() -> int:
    p = subprocess.Popen(["true"])
    p.wait()
    return p.pid


# --- 1. overwrite that cannot destroy ------------------------------------------------------------------------


def test_overwrite_never_replaces_a_foreign_folder(tmp_path):
    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "thesis.tex").write_text("years of work")
    with pytest.raises(BuildError, match="not a benchmark build"):
        build_benchmark(foreign, PRESETS["smoke"], overwrite=True)
    assert (foreign / "thesis.tex").read_text() == "years of work"
    # one of our builds with a user's file added is foreign too
    ours = fake_build(tmp_path / "ours")
    (ours / "notes.txt").write_text("keep")
    with pytest.raises(BuildError, match="not a benchmark build"):
        build_benchmark(ours, PRESETS["smoke"], overwrite=True)
    assert (ours / "notes.txt").exists()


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


# --- 2./3. strict resume, one writer ---------------------------------------------------------------------------


def test_check_resume_lists_every_difference_and_allows_only_named_safe_fields():
    saved = {"lr": 5e-4, "batch_size": 64, "steps": 100, "resume": False, "cfg_weight": math.nan}
    new = {"lr": 0.05, "batch_size": 32, "steps": 200, "resume": True, "cfg_weight": math.nan}
    with pytest.raises(RunDirError) as err:
        check_resume(saved, new, overridable=("steps",), overrides=())
    msg = str(err.value)
    assert "lr: 0.0005 (checkpoint) -> 0.05 (now)" in msg and "batch_size: 64" in msg and "steps" in msg
    assert "--run.resume_override steps" in msg and "resume:" not in msg and "cfg_weight" not in msg
    same_but_steps = {**saved, "steps": 200}
    assert check_resume(saved, same_but_steps, ("steps",), ("steps",)) == {"steps": (100, 200)}
    with pytest.raises(RunDirError, match="not overridable"):
        check_resume(saved, saved, ("steps",), ("lr",))


def test_lock_refuses_a_live_writer_and_takes_over_a_dead_one(tmp_path):
    holder = subprocess.Popen(["sleep", "30"])
    try:
        from dial_trl.run_dir import _process_start

        (tmp_path / LOCK_FILE).write_text(
            json.dumps(
                {"pid": holder.pid, "host": socket.gethostname(), "start": _process_start(holder.pid), "time": "t"}
            )
        )
        with pytest.raises(RunDirError, match=f"in use by pid {holder.pid}"):
            RunDirLock(tmp_path).acquire()
    finally:
        holder.kill()
        holder.wait()
    (tmp_path / LOCK_FILE).write_text(json.dumps({"pid": dead_pid(), "host": socket.gethostname(), "start": "1"}))
    (tmp_path / "checkpoints").mkdir()
    litter = tmp_path / "checkpoints" / ".last.pt.tmp-99999"
    litter.write_bytes(b"")
    lock = RunDirLock(tmp_path).acquire()  # stale: taken over, and the dead writer's temp file removed
    assert json.loads((tmp_path / LOCK_FILE).read_text())["pid"] == os.getpid()
    assert not litter.exists()
    lock.release()
    assert not (tmp_path / LOCK_FILE).exists()
    (tmp_path / LOCK_FILE).write_text(json.dumps({"pid": 1, "host": "elsewhere", "start": "1"}))
    with pytest.raises(RunDirError, match="elsewhere"):  # another host's lock is never broken automatically
        RunDirLock(tmp_path).acquire()


@pytest.fixture(scope="module")
def sft_run(tmp_path_factory, smoke_benchmark, load_recipe):
    """One in-process smoke SFT run (40 steps) to resume, lock and break."""
    sft = load_recipe("sft")
    run = tmp_path_factory.mktemp("faults") / "sft"
    sft.main(
        [
            "--preset",
            "smoke",
            "--data.dataset",
            str(smoke_benchmark),
            "--run.dir",
            str(run),
            "--run.wandb",
            "false",
            "--run.checkpoint_every",
            "10",
        ]
    )
    return sft, run, smoke_benchmark


def test_resume_with_changed_settings_is_refused_before_anything_is_written(sft_run, capsys):
    sft, run, bench = sft_run
    before = {f: (run / f).read_bytes() for f in ("config.json", "metrics.jsonl", "machines.jsonl")}
    args = [
        "--preset",
        "smoke",
        "--data.dataset",
        str(bench),
        "--run.dir",
        str(run),
        "--run.wandb",
        "false",
        "--run.resume",
        "true",
    ]
    with pytest.raises(SystemExit) as err:
        sft.main([*args, "--run.checkpoint_every", "10", "--optim.lr", "0.05", "--optim.batch_size", "8"])
    assert "optim.lr: 0.0005 (checkpoint) -> 0.05 (now)" in str(err.value.code)
    assert "optim.batch_size: 16 (checkpoint) -> 8 (now)" in str(err.value.code)
    assert {f: (run / f).read_bytes() for f in before} == before  # config.json was not rewritten
    # a safe field, named explicitly, is accepted and logged
    sft.main([*args, "--run.checkpoint_every", "10", "--optim.steps", "42", "--run.resume_override", "optim.steps"])
    change = json.loads((run / "config_changes.jsonl").read_text().splitlines()[-1])
    assert change["step"] == 40 and change["changes"] == {"optim.steps": {"from": 40, "to": 42}}
    assert json.loads((run / "config.json").read_text())["optim"]["steps"] == 42
    assert load_checkpoint(run / "checkpoints" / "last.pt")["step"] == 42


def test_a_second_writer_is_refused_naming_the_holder(sft_run):
    sft, run, bench = sft_run
    holder = subprocess.Popen(["sleep", "30"])
    try:
        from dial_trl.run_dir import _process_start

        (run / LOCK_FILE).write_text(
            json.dumps(
                {"pid": holder.pid, "host": socket.gethostname(), "start": _process_start(holder.pid), "time": "t"}
            )
        )
        rows = (run / "metrics.jsonl").read_text()
        with pytest.raises(SystemExit) as err:
            sft.main(
                [
                    "--preset",
                    "smoke",
                    "--data.dataset",
                    str(bench),
                    "--run.dir",
                    str(run),
                    "--run.wandb",
                    "false",
                    "--run.resume",
                    "true",
                    "--run.checkpoint_every",
                    "10",
                    "--optim.steps",
                    "42",
                ]
            )
        assert f"in use by pid {holder.pid}" in str(err.value.code)
        assert (run / "metrics.jsonl").read_text() == rows  # nothing logged twice
    finally:
        holder.kill()
        holder.wait()
        (run / LOCK_FILE).unlink(missing_ok=True)


def test_nan_stop_keeps_the_last_finite_checkpoint_and_names_it(tmp_path, smoke_benchmark, load_recipe, monkeypatch):
    sft = load_recipe("sft")
    calls = {"n": 0}
    real_step = torch.optim.AdamW.step

    def poisoned_step(self, *a, **k):  # weights turn NaN after step 15 while every loss stays finite
        out = real_step(self, *a, **k)
        calls["n"] += 1
        if calls["n"] == 15:
            with torch.no_grad():
                self.param_groups[0]["params"][0].fill_(float("nan"))
        return out

    monkeypatch.setattr(torch.optim.AdamW, "step", poisoned_step)
    run = tmp_path / "nan"
    with pytest.raises(SystemExit) as err:
        sft.main(
            [
                "--preset",
                "smoke",
                "--data.dataset",
                str(smoke_benchmark),
                "--run.dir",
                str(run),
                "--run.wandb",
                "false",
                "--run.checkpoint_every",
                "10",
                "--eval.every",
                "40",
            ]
        )
    msg = str(err.value.code)
    assert "step 10)" in msg and str(run / "checkpoints" / "last.pt") in msg, msg
    payload = load_checkpoint(run / "checkpoints" / "last.pt")
    assert payload["step"] == 10 and nonfinite_tensors(payload["model"]) == []


def test_nan_before_any_checkpoint_says_none_was_written(tmp_path, smoke_benchmark, load_recipe, monkeypatch):
    sft = load_recipe("sft")
    monkeypatch.setattr(torch.nn.utils, "clip_grad_norm_", lambda *a, **k: torch.tensor(float("inf")))
    run = tmp_path / "nan0"
    with pytest.raises(SystemExit) as err:
        sft.main(
            ["--preset", "smoke", "--data.dataset", str(smoke_benchmark), "--run.dir", str(run), "--run.wandb", "false"]
        )
    assert "non-finite gradient norm" in str(err.value.code) and "No checkpoint was written" in str(err.value.code)
    assert not (run / "checkpoints" / "last.pt").exists()


# --- 4. deterministic builds ------------------------------------------------------------------------------------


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
    # nothing of the build; only the (empty) lock file that concurrent builders of this directory take turns on
    assert [p.name for p in tmp_path.iterdir()] == [".bench.lock"]
    assert (tmp_path / ".bench.lock").stat().st_size == 0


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


def test_checkpoint_disk_full_says_so_and_keeps_the_previous_one(tmp_path, monkeypatch):
    path = tmp_path / "last.pt"
    save_checkpoint(path, {"step": 1})
    monkeypatch.setattr(
        torch,
        "save",
        lambda *a, **k: (_ for _ in ()).throw(RuntimeError("[enforce fail] basic_ios::clear: iostream error")),
    )
    with pytest.raises(CheckpointError, match="disk full"):
        save_checkpoint(path, {"step": 2})
    monkeypatch.undo()
    assert load_checkpoint(path)["step"] == 1
    assert [p.name for p in tmp_path.iterdir()] == ["last.pt"]


# --- 5. validated inputs ------------------------------------------------------------------------------------------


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
    "recipe,cls,argv,what",
    [
        ("sft", "SFTConfig", ["--optim.batch_size", "0"], "--optim.batch_size 0: must be >= 1"),
        ("sft", "SFTConfig", ["--run.log_every", "0"], "--run.log_every 0: must be >= 1"),
        ("sft", "SFTConfig", ["--run.threads", "0"], "--run.threads 0: must be >= 1"),
        ("sft", "SFTConfig", ["--eval.cfg_weight", "nan"], "--eval.cfg_weight nan: must be a finite number"),
        ("sft", "SFTConfig", ["--eval.num_steps", "0"], "--eval.num_steps 0: must be >= 1"),
        ("sft", "SFTConfig", ["--optim.steps", "0"], "--optim.steps 0: must be >= 1"),
        ("sft", "SFTConfig", ["--optim.betas", "0.9", "1.5"], "--optim.betas 1.5: must be <= 1.0"),
        ("sft", "SFTConfig", ["--model.dim", "30"], "must be divisible by --model.heads"),
        ("sft", "SFTConfig", ["--optim.stepz", "3"], "unrecognized arguments: --optim.stepz"),
        ("sft", "SFTConfig", ["--optim.steps", "many"], "optim.steps"),
        ("sft", "SFTConfig", ["--preset", "nope"], "--preset nope: unknown; the presets are"),
        ("sft", "SFTConfig", ["--preset", "smoke", "--config_path", "x.yaml"], "either --preset or --config_path"),
        ("grpo_multi_intent", "GRPOConfig", ["--groups.num_intents", "9"], "--groups.num_intents 9: must be <= 8"),
        (
            "grpo_multi_intent",
            "GRPOConfig",
            ["--groups.group_size", "12"],
            "must be a multiple of --groups.num_intents",
        ),
        ("grpo_multi_intent", "GRPOConfig", ["--loss.kl_coef", "nan"], "--loss.kl_coef nan: must be a finite number"),
        ("grpo_multi_intent", "GRPOConfig", ["--optim.iterations", "0"], "--optim.iterations 0: must be >= 1"),
        ("grpo_multi_intent", "GRPOConfig", ["--groups.strategy", "best"], "--groups.strategy 'best': must be one of"),
    ],
)
def test_config_fields_are_validated_at_parse_time(load_recipe, capsys, recipe, cls, argv, what):
    mod = load_recipe(recipe)
    with pytest.raises(SystemExit) as err:
        parse_config(getattr(mod, cls), argv, presets_dir=mod.PRESETS_DIR)
    assert err.value.code == 2
    assert what in capsys.readouterr().err


def test_checkpoint_dataset_is_verified_by_hash_never_rebuilt(tmp_path, smoke_benchmark):
    gone = tmp_path / "gone"
    with pytest.raises(DatasetError, match="is gone.*same content hash abc"):
        ensure_benchmark(gone, "smoke", expect_hash="abc")
    assert not gone.exists()
    with pytest.raises(DatasetError, match="other data"):
        ensure_benchmark(smoke_benchmark, expect_hash="abc")
    found = json.loads((smoke_benchmark / META_FILE).read_text())["content_hash"]
    assert ensure_benchmark(smoke_benchmark, expect_hash=found).meta["content_hash"] == found


def test_model_config_mismatch_is_one_line(tmp_path):
    from dial_trl.policy.normalizer import Normalizer

    cfg = {"dim": 32, "encoder_depth": 1, "head_depth": 1, "heads": 2, "image_keys": [keys.BEV]}
    policy = make_policy(cfg, Normalizer.identity())
    save_checkpoint(tmp_path / "c.pt", {"model": policy.state_dict(), "model_config": {**cfg, "dim": 64}})
    with pytest.raises(CheckpointError, match="another architecture"):
        policy_from_checkpoint(tmp_path / "c.pt")


def test_corrupt_eval_cache_entry_is_dropped_and_recomputed(tmp_path):
    from dial_trl.evaluation.cache import EvalCache

    ckpt = tmp_path / "m.pt"
    ckpt.write_bytes(b"weights")
    cache = EvalCache(tmp_path / "cache")
    assert cache.get("x", [ckpt], {"a": 1}, lambda: {"v": torch.tensor(1.0)})["v"] == 1.0
    entry = next((tmp_path / "cache").glob("x-*.pt"))
    entry.write_bytes(b"\x80garbage")
    again = EvalCache(tmp_path / "cache")
    assert again.get("x", [ckpt], {"a": 1}, lambda: {"v": torch.tensor(2.0)})["v"] == 2.0
    assert again.computed == 1
    assert EvalCache(tmp_path / "cache").get("x", [ckpt], {"a": 1}, lambda: 1 / 0)["v"] == 2.0


# --- 6. reward mask -----------------------------------------------------------------------------------------------


def test_padding_raters_are_weighted_once_in_the_training_reward():
    v = 8.0
    keep, lane = straight(v), straight(v, y=3.5)
    padded = pad_rater_trajectories([[keep, lane]], [[9.0, 5.0]])
    assert padded.mask.tolist() == [[True, True, False]] and padded.scores.tolist() == [[9.0, 5.0, 5.0]]
    pred = torch.as_tensor(lane, dtype=torch.float32)[None, None]  # [G=1, K=1]: on the 5-rated rater
    # the reference: the same formula over the two real raters, no padding at all
    two = shaped_rfs(
        pred[0],
        torch.as_tensor(np.stack([keep, lane]), dtype=torch.float32)[None],
        torch.tensor([[9.0, 5.0]]),
        torch.tensor([v]),
        aggregation="softmax",
        temperature=0.3,
    ).score
    w5 = math.exp(0.3 * 5) / (math.exp(0.3 * 9) + math.exp(0.3 * 5))
    assert float(two) == pytest.approx(
        5 * w5
        + 9
        * (1 - w5)
        * float(
            shaped_rfs(
                pred[0],
                torch.as_tensor(keep, dtype=torch.float32)[None, None],
                torch.tensor([[1.0]]),
                torch.tensor([v]),
                aggregation="max",
                temperature=0.0,
                floor=False,
            ).score
        ),
        rel=1e-5,
    )
    scenes = {
        keys.STATE: torch.zeros(1, 16, 6),
        keys.INIT_SPEED: torch.tensor([[v]]),
        keys.ROUTE: torch.zeros(1, 1, dtype=torch.long),
        keys.BEV: torch.zeros(1, 3, 64, 64, dtype=torch.uint8),
        keys.ACTION: torch.as_tensor(keep, dtype=torch.float32)[None],
        keys.RATER_TRAJECTORIES: padded.trajectories,
        keys.RATER_SCORES: padded.scores,
        keys.RATER_MASK: padded.mask,
    }
    from tensordict import TensorDict

    env = SceneBanditEnv(TensorDict(scenes, batch_size=[1]), 1, 1, make_reward_fn("main"))
    td = env.reset()
    td["action"] = pred
    reward = env.step(td)["next", "reward"]
    assert float(reward) == pytest.approx(float(two), rel=1e-6)
    unmasked = make_reward_fn("main")(pred, padded.trajectories, padded.scores, torch.tensor([v]))
    assert float(unmasked) != pytest.approx(float(two), rel=1e-3)  # what padding did before: 5 counted twice


# --- 7. WOD-E2E ---------------------------------------------------------------------------------------------------


def test_mixed_episode_lengths_convert(tmp_path):
    rated = [(straight(8), 9.0), (straight(8, y=3.5), 4.0)]
    recs = [make_record("one", 0, rated)] + [make_record("three", i, rated) for i in range(3)]
    write_records(tmp_path / "val.tfrecord", recs)
    stats = convert_wod_e2e(
        [tmp_path / "val.tfrecord"], tmp_path / "val", ConvertOptions(split="val", cameras=("FRONT",))
    )
    table = load_frames(tmp_path / "val")
    assert stats.frames_written == 4 and table.frames.batch_size[0] == 4
    assert table.frames[keys.RATER_MASK].tolist() == [[True, True, False]] * 4
    st = json.loads((tmp_path / "val" / "meta" / "stats.json").read_text())
    assert np.asarray(st[keys.STATE]["mean"]).shape == (6,)


def test_stale_index_is_never_reused_for_other_inputs(tmp_path):
    bad = tmp_path / "bad.tfrecord"
    write_records(bad, [make_record("x", 0, [])])  # val frame without raters: nothing survives
    with pytest.raises(ValueError, match="no frame survived"):
        convert_wod_e2e([bad], tmp_path / "val", ConvertOptions(split="val", cameras=("FRONT",)))
    assert (tmp_path / "val.parts" / "index.json").exists()
    good = [tmp_path / "a.tfrecord", tmp_path / "b.tfrecord"]
    rated = [(straight(8), 9.0)]
    write_records(good[0], [make_record("s1", i, rated) for i in range(6)])
    write_records(good[1], [make_record("s2", i, rated) for i in range(6)])
    stats = convert_wod_e2e(good, tmp_path / "val", ConvertOptions(split="val", cameras=("FRONT",)))
    assert stats.records == 12 and stats.frames_written == 12


def test_length_field_is_checked_against_the_file_and_garbage_payloads_are_located(tmp_path):
    import struct

    length = struct.pack("<Q", 2**40)
    (tmp_path / "huge.tfrecord").write_bytes(length + struct.pack("<I", masked_crc(length)) + b"abc")
    with pytest.raises(TFRecordError, match="truncated record at byte offset 0"):
        list(iter_records(tmp_path / "huge.tfrecord"))
    write_records(tmp_path / "g.tfrecord", [make_record("s", 0, []), b"\xff\xff\xff\xff garbage"])
    second = [o for o, _ in iter_records(tmp_path / "g.tfrecord")][1]
    with pytest.raises(TFRecordError, match=f"g.tfrecord: the record at byte offset {second} is not an E2EDFrame"):
        convert_wod_e2e([tmp_path / "g.tfrecord"], tmp_path / "out", ConvertOptions(cameras=("FRONT",)))


def test_submission_parameter_count_and_optional_fields():
    assert format_num_parameters(77994) == "78K"
    assert format_num_parameters(1_370_000) == "1370K"
    assert format_num_parameters(3_200_000_000) == "3200M" and format_num_parameters(25_000_000) == "25M"
    assert format_num_parameters(512) == "512"
    traj = torch.zeros(1, 20, 2)
    data = build_submission(
        ["f-000"],
        traj,
        account_name="me@x.org",
        method_name="dial",
        num_model_parameters=77994,
        method_link="https://example.org/dial",
        uses_public_model_pretraining=True,
        public_model_names=["pi0"],
    )
    sub = validate_submission(data, ["f-000"])
    assert (
        sub.num_model_parameters,
        sub.method_link,
        sub.uses_public_model_pretraining,
        list(sub.public_model_names),
    ) == ("78K", "https://example.org/dial", True, ["pi0"])
    with pytest.raises(ValueError, match="multiplier suffix"):
        build_submission(["f-000"], traj, account_name="me@x.org", method_name="dial", num_model_parameters="77,994")
    helptext = subprocess.run(
        [sys.executable, "tools/write_submission.py", "--help"], cwd=ROOT, capture_output=True, text=True
    ).stdout
    for flag in ("--method-link", "--uses-public-model-pretraining", "--public-model-names", "--num-model-parameters"):
        assert flag in helptext


# --- kill loops ---------------------------------------------------------------------------------------------------


def kill_loop(cmd: list[str], run: Path, kills: int, rng: random.Random, max_delay: float) -> int:
    """Run ``cmd`` (``--resume`` appended once a checkpoint exists), SIGKILL it at a random moment after it has
    started (its line in machines.jsonl is written once its setup is validated), ``kills`` times, then let it
    finish. Returns the number of kills that landed before the process ended by itself."""
    landed = 0
    machines = run / "machines.jsonl"
    for attempt in range(kills + 1):
        resume = ["--run.resume", "true"] if (run / "checkpoints" / "last.pt").exists() else []
        started = len(machines.read_text().splitlines()) if machines.exists() else 0
        proc = subprocess.Popen(
            cmd + resume, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True
        )
        if attempt == kills:
            _, err = proc.communicate(timeout=600)
            assert proc.returncode == 0, err.decode()[-3000:]
            break
        deadline = time.time() + 180
        while (
            proc.poll() is None
            and time.time() < deadline
            and (not machines.exists() or len(machines.read_text().splitlines()) == started)
        ):
            time.sleep(0.05)
        time.sleep(rng.uniform(0.05, max_delay))
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            landed += 1
        proc.wait()
    return landed


def weights(path: Path) -> dict:
    return load_checkpoint(path)["model"]


@pytest.mark.slow
def test_sigkill_at_random_moments_then_resume_gives_bit_identical_weights(tmp_path, smoke_benchmark, load_recipe):
    rng = random.Random(14)
    base = [
        sys.executable,
        "recipes/sft.py",
        "--preset",
        "smoke",
        "--data.dataset",
        str(smoke_benchmark),
        "--run.wandb",
        "false",
        "--optim.steps",
        "24",
        "--run.checkpoint_every",
        "4",
        "--eval.every",
        "12",
        "--run.threads",
        "1",
    ]
    ref = tmp_path / "sft-ref"
    subprocess.run(base + ["--run.dir", str(ref)], cwd=ROOT, check=True, capture_output=True)
    killed = tmp_path / "sft-killed"
    assert kill_loop(base + ["--run.dir", str(killed)], killed, 2, rng, 1.5) >= 1
    a, b = weights(ref / "checkpoints" / "last.pt"), weights(killed / "checkpoints" / "last.pt")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert not list(killed.rglob(".*.tmp-*")) and not (killed / LOCK_FILE).exists()
    steps = [r["step"] for r in map(json.loads, (killed / "metrics.jsonl").read_text().splitlines())]
    assert steps == [r["step"] for r in map(json.loads, (ref / "metrics.jsonl").read_text().splitlines())]

    grpo = [
        sys.executable,
        "recipes/grpo_multi_intent.py",
        "--preset",
        "smoke",
        "--init.sft_checkpoint",
        str(ref / "checkpoints" / "last.pt"),
        "--run.wandb",
        "false",
        "--optim.iterations",
        "8",
        "--run.checkpoint_every",
        "1",
        "--eval.every",
        "4",
        "--run.threads",
        "1",
    ]
    gref = tmp_path / "grpo-ref"
    subprocess.run(grpo + ["--run.dir", str(gref)], cwd=ROOT, check=True, capture_output=True)
    gkilled = tmp_path / "grpo-killed"
    assert kill_loop(grpo + ["--run.dir", str(gkilled)], gkilled, 1, rng, 0.8) >= 1
    a, b = weights(gref / "checkpoints" / "last.pt"), weights(gkilled / "checkpoints" / "last.pt")
    assert all(torch.equal(a[k], b[k]) for k in a)
    steps = [r["step"] for r in map(json.loads, (gkilled / "metrics.jsonl").read_text().splitlines())]
    assert steps == [r["step"] for r in map(json.loads, (gref / "metrics.jsonl").read_text().splitlines())]

    # a GRPO checkpoint given as the SFT one is refused in one line (it used to suggest building over '.')
    grpo_recipe = load_recipe("grpo_multi_intent")
    with pytest.raises(SystemExit) as err:
        grpo_recipe.main(
            [
                "--preset",
                "smoke",
                "--init.sft_checkpoint",
                str(gref / "checkpoints" / "last.pt"),
                "--run.dir",
                str(tmp_path / "wrong"),
                "--run.wandb",
                "false",
            ]
        )
    assert "not an SFT one" in str(err.value.code) and "--out ." not in str(err.value.code)
