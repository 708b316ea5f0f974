"""Shared fixtures. Tests never reach the network: W&B is disabled and the hubs are offline."""

import os

os.environ.setdefault("WANDB_MODE", "disabled")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")
# Idle OpenMP threads sleep (dial_trl/runtime/threads.py): set before torch loads, inherited by subprocess recipes.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import json  # noqa: E402
import struct  # noqa: E402
from pathlib import Path  # noqa: E402

import pytest  # noqa: E402


@pytest.fixture(scope="session")
def smoke_benchmark(tmp_path_factory):
    """The smoke preset, built once per test session (~15 s on 2 cores)."""
    from dial_trl.benchmark.build import PRESETS, build_benchmark

    return build_benchmark(tmp_path_factory.mktemp("bench") / "smoke", PRESETS["smoke"], workers=2)


@pytest.fixture(scope="session")
def load_recipe():
    """``recipes.<name>`` (the recipes are an importable package; their configs are plain dataclasses)."""
    import importlib

    return lambda name: importlib.import_module(f"recipes.{name}")


@pytest.fixture(scope="session")
def load_tool():
    """``tools/<name>.py`` as a module, registered in ``sys.modules`` (its config dataclass resolves its annotations
    through it), loaded once per session."""
    import importlib.util
    import sys

    def load(name: str):
        key = f"dial_trl_tool_{name}"
        if key not in sys.modules:
            spec = importlib.util.spec_from_file_location(key, Path(__file__).parents[1] / "tools" / f"{name}.py")
            module = importlib.util.module_from_spec(spec)
            sys.modules[key] = module
            spec.loader.exec_module(module)
        return sys.modules[key]

    return load


@pytest.fixture(scope="session")
def smoke_sft_pair(tmp_path_factory, smoke_benchmark, load_recipe):
    """(intent, ordinary) last checkpoints of two 4-step smoke SFT runs on the smoke benchmark, trained once per
    session (tests copy them before changing anything)."""
    import signal

    root = tmp_path_factory.mktemp("sft_pair")
    sft = load_recipe("sft")
    old = signal.getsignal(signal.SIGINT)  # a training run installs its Ctrl-C handler
    common = ["--preset", "smoke", "--data.dataset", str(smoke_benchmark), "--run.wandb", "false"]
    common += ["--optim.steps", "4", "--eval.every", "100"]
    intent = sft.main([*common, "--run.dir", str(root / "intent")])
    ordinary = sft.main([*common, "--loss.unconditional", "true", "--run.dir", str(root / "ordinary")])
    signal.signal(signal.SIGINT, old)
    return intent, ordinary


# --- W&B offline files, read back (what a run really sent, without a network) ----------------------------------


def read_wandb_records(path: Path) -> list:
    """Every ``Record`` of a ``run-*.wandb`` file: a 7-byte header (":W&B", 0xBEE1, a version byte), then 32 KiB
    blocks of chunks, each ``crc32 | length (uint16) | type`` (1 full, 2 first, 3 middle, 4 last)."""
    from wandb.proto import wandb_internal_pb2 as pb

    data = path.read_bytes()
    ident, magic, version = struct.unpack("<4sHB", data[:7])
    assert (ident, magic) == (b":W&B", 0xBEE1) and version in (0, 1)
    block, pos, raw, buf = 32768, 7, [], b""
    while pos + 7 <= len(data):
        left = block - pos % block
        if left < 7:
            pos += left
            continue
        _, length, kind = struct.unpack("<IHB", data[pos : pos + 7])
        if kind == 0:  # zero padding to the end of the block
            pos += left
            continue
        chunk, pos = data[pos + 7 : pos + 7 + length], pos + 7 + length
        if kind == 1:
            raw.append(chunk)
        elif kind == 2:
            buf = chunk
        elif kind == 3:
            buf += chunk
        elif kind == 4:
            raw.append(buf + chunk)
    out = []
    for r in raw:
        rec = pb.Record()
        rec.ParseFromString(r)
        out.append(rec)
    return out


def history_rows(run_dir: Path) -> list[dict]:
    """History rows of every offline run under ``run_dir/wandb`` (in folder order), or of one ``.wandb`` file."""
    rows = []
    files = [run_dir] if run_dir.is_file() else sorted(run_dir.glob("wandb/offline-run-*/run-*.wandb"))
    for f in files:
        for rec in read_wandb_records(f):
            if rec.WhichOneof("record_type") == "history":
                rows.append({(i.key or "/".join(i.nested_key)): json.loads(i.value_json) for i in rec.history.item})
    return rows


@pytest.fixture(scope="session")
def wandb_history():
    """``history_rows(run_dir)``: the history rows of every offline W&B run under ``run_dir/wandb`` (or of one
    ``run-*.wandb`` file)."""
    return history_rows


@pytest.fixture(scope="session")
def wandb_records():
    """``read_wandb_records(path)``: every record of one offline ``run-*.wandb`` file."""
    return read_wandb_records


@pytest.fixture(scope="module")
def pool(smoke_benchmark):
    """The smoke benchmark's RFS pool frames (one read per test module)."""
    from dial_trl.data import load_frames

    return load_frames(smoke_benchmark / "rfs_pool").frames
