"""Plumbing shared by the recipes: run directories, the default benchmark on first use, metric logging
(console, ``metrics.jsonl``, W&B offline through TorchRL's ``WandbLogger``), LR schedules, policy checkpoints."""

from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path
from typing import Any

import torch

from dial_trl import keys
from dial_trl.checkpoint import CheckpointError, load_checkpoint
from dial_trl.data import Benchmark, load_benchmark
from dial_trl.policy.model import FlowPolicy
from dial_trl.policy.normalizer import Normalizer
from dial_trl.splits import NUM_HELD_OUT, held_out_mask

CHECKPOINT_DIR = "checkpoints"
LAST = "last.pt"
MACHINES = "machines.jsonl"


class RunDirError(RuntimeError):
    """A run directory would be silently reused or overwritten."""


def machine_info() -> dict[str, Any]:
    """What a result depends on besides code, data and seeds.

    Runs are bit-exact on one machine but not across CPUs: the instruction set torch dispatches its kernels to
    (``torch.backends.cpu.get_cpu_capability()``) changes float rounding, and training amplifies it (README,
    "Reproducibility"). So every run directory records the machine of each of its segments.
    """
    cpu = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cpu": cpu, "cpu_capability": torch.backends.cpu.get_cpu_capability(), "threads": torch.get_num_threads(),
            "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", "unset"),
            "torch": torch.__version__, "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None}


def describe_machine(info: dict[str, Any]) -> str:
    gpu = f", {info['cuda']}" if info.get("cuda") else ""
    return f"{info['cpu']} ({info['cpu_capability']}, {info['threads']} threads{gpu}), torch {info['torch']}"


def prepare_run_dir(run_dir: str | Path, resume: bool) -> Path:
    """Create ``run_dir``; refuse to reuse one that holds checkpoints unless resuming, and vice versa.

    Appends this segment's :func:`machine_info` to ``machines.jsonl`` in the run directory (one line per start or
    resume), so a report can say where its numbers were computed.
    """
    run_dir = Path(run_dir)
    last = run_dir / CHECKPOINT_DIR / LAST
    if resume and not last.exists():
        raise RunDirError(f"--resume: no checkpoint at {last}")
    if not resume and last.exists():
        raise RunDirError(f"{run_dir} already holds a run ({last}); pass --resume to continue it, or choose "
                          "another --exp-name / --run-dir")
    (run_dir / CHECKPOINT_DIR).mkdir(parents=True, exist_ok=True)
    with open(run_dir / MACHINES, "a") as f:
        f.write(json.dumps({"time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "resume": resume,
                            **machine_info()}) + "\n")
    return run_dir


def ensure_benchmark(path: str | Path, preset: str = "default", image_keys: tuple[str, ...] | None = None
                     ) -> Benchmark:
    """Load the benchmark at ``path``, building it with ``preset`` first when the directory does not exist."""
    path = Path(path)
    if not path.exists():
        from dial_trl.benchmark.build import PRESETS, build_benchmark

        print(f"[data] {path} not found: building the '{preset}' benchmark there (first use)")
        build_benchmark(path, PRESETS[preset])
    return load_benchmark(path, image_keys)


def pool_held_out(bench: Benchmark) -> torch.Tensor:
    """Held-out mask [N] of the pool frames: the DIAL §4.1 hash split, scaled to the pool size (100 of 438)."""
    ids = bench.pool.frame_sequence_ids()
    n_held = min(NUM_HELD_OUT, max(1, round(NUM_HELD_OUT * len(set(ids)) / 438)))
    mask = dict(zip(bench.pool.sequence_ids, held_out_mask(bench.pool.sequence_ids, n_held), strict=True))
    return torch.tensor([mask[s] for s in ids])


def warmup_cosine(step: int, warmup: int, total: int, final_fraction: float = 0.1) -> float:
    """LR multiplier: linear warm-up to 1 over ``warmup`` steps, cosine decay to ``final_fraction`` at ``total``."""
    if step < warmup:
        return (step + 1) / max(warmup, 1)
    progress = min((step - warmup) / max(total - warmup, 1), 1.0)
    return final_fraction + (1 - final_fraction) * 0.5 * (1 + math.cos(math.pi * progress))


def _scalar(v: Any) -> float:
    return float(v.detach()) if torch.is_tensor(v) else float(v)


class MetricLogger:
    """Scalars to ``metrics.jsonl`` (always), W&B (offline unless WANDB_MODE says otherwise) and the console."""

    def __init__(self, run_dir: Path, exp_name: str, config: dict[str, Any], use_wandb: bool = True,
                 project: str = "dial_trl"):
        self.path = run_dir / "metrics.jsonl"
        self.wandb = None
        if use_wandb and os.environ.get("WANDB_MODE", "offline") != "disabled":
            from torchrl.record.loggers import WandbLogger

            os.environ.setdefault("WANDB_MODE", "offline")
            os.environ.setdefault("WANDB_SILENT", "true")
            self.wandb = WandbLogger(exp_name=exp_name, offline=True, save_dir=str(run_dir), project=project,
                                     config=config, log_env_packages=False)
        self.t0 = time.time()

    def log(self, step: int, metrics: dict[str, float]) -> None:
        row = {"step": step, "time_s": round(time.time() - self.t0, 2),
               **{k: _scalar(v) for k, v in metrics.items()}}
        with self.path.open("a") as f:
            f.write(json.dumps(row) + "\n")
        if self.wandb is not None:
            for k, v in metrics.items():
                self.wandb.log_scalar(k, _scalar(v), step=step)

    def close(self) -> None:
        if self.wandb is not None:
            import wandb

            wandb.finish()

    @property
    def wandb_dir(self) -> str | None:
        return str(self.path.parent / "wandb") if self.wandb is not None else None


def read_metrics(run_dir: str | Path) -> list[dict[str, float]]:
    path = Path(run_dir) / "metrics.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()] if path.exists() else []


def truncate_metrics(run_dir: Path, after_step: int) -> None:
    """On resume, drop rows logged after the checkpoint's step (they will be logged again)."""
    rows = [r for r in read_metrics(run_dir) if r["step"] <= after_step]
    (run_dir / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))


def make_policy(model_config: dict[str, Any], normalizer: Normalizer) -> FlowPolicy:
    return FlowPolicy(normalizer, image_keys=tuple(model_config["image_keys"]), dim=model_config["dim"],
                      encoder_depth=model_config["encoder_depth"], head_depth=model_config["head_depth"],
                      heads=model_config["heads"])


def policy_from_checkpoint(path: str | Path) -> tuple[FlowPolicy, dict[str, Any]]:
    """Rebuild the policy (weights and normalisation statistics) from a recipe checkpoint."""
    payload = load_checkpoint(path)
    if "model" not in payload or "model_config" not in payload:
        raise CheckpointError(f"{path} is not a dial_trl policy checkpoint")
    policy = make_policy(payload["model_config"], Normalizer.identity())
    policy.load_state_dict(payload["model"])
    return policy, payload


def fit_normalizer(frames: Any) -> Normalizer:
    return Normalizer.fit(frames[keys.ACTION], frames[keys.STATE], frames[keys.INIT_SPEED])
