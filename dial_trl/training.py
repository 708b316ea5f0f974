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
from dial_trl.data import Benchmark, DatasetError, load_benchmark
from dial_trl.policy.model import FlowPolicy
from dial_trl.policy.normalizer import Normalizer
from dial_trl.run_dir import RunDirError, RunDirLock, atomic_write_text
from dial_trl.splits import held_out_count, held_out_mask

CHECKPOINT_DIR = "checkpoints"
LAST = "last.pt"
MACHINES = "machines.jsonl"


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
    return {
        "cpu": cpu,
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "threads": torch.get_num_threads(),
        "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", "unset"),
        "torch": torch.__version__,
        "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
    }


def describe_machine(info: dict[str, Any]) -> str:
    gpu = f", {info['cuda']}" if info.get("cuda") else ""
    return f"{info['cpu']} ({info['cpu_capability']}, {info['threads']} threads{gpu}), torch {info['torch']}"


def prepare_run_dir(run_dir: str | Path, resume: bool) -> tuple[Path, RunDirLock]:
    """Check ``run_dir`` against ``resume`` and take its lock; nothing else is written yet.

    Refuses to start a new run where checkpoints exist, and to resume where none does. Returns the directory and
    the held :class:`~dial_trl.run_dir.RunDirLock` (released at exit). Call :func:`record_machine` once the
    resume has been validated.
    """
    run_dir = Path(run_dir)
    last = run_dir / CHECKPOINT_DIR / LAST
    if resume and not last.exists():
        raise RunDirError(f"--run.resume: no checkpoint at {last}")
    if not resume and last.exists():
        raise RunDirError(
            f"{run_dir} already holds a run ({last}); pass --run.resume true to continue it, or choose "
            "another --run.exp_name / --run.dir"
        )
    lock = RunDirLock(run_dir).acquire()
    if not resume and last.exists():  # another process finished a first checkpoint while we waited for nothing
        lock.release()
        raise RunDirError(f"{run_dir} already holds a run ({last})")
    (run_dir / CHECKPOINT_DIR).mkdir(parents=True, exist_ok=True)
    return run_dir, lock


def record_machine(run_dir: Path, resume: bool) -> None:
    """Append this segment's :func:`machine_info` to ``machines.jsonl`` (one line per start or resume), so a
    report can say where its numbers were computed."""
    with open(run_dir / MACHINES, "a") as f:
        f.write(
            json.dumps({"time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "resume": resume, **machine_info()})
            + "\n"
        )


def ensure_benchmark(
    path: str | Path,
    preset: str = "default",
    image_keys: tuple[str, ...] | None = None,
    *,
    expect_hash: str | None = None,
    build_missing: bool = True,
) -> Benchmark:
    """Load the benchmark at ``path``; build it with ``preset`` first when it does not exist and
    ``build_missing`` (a new SFT run's first use of the default data).

    With ``expect_hash`` (a resumed run, or GRPO reading its SFT run's data) the data must be the very data the
    checkpoint was trained on: a different content hash is a :class:`~dial_trl.data.DatasetError`. Nothing is
    ever built then, nor when ``build_missing`` is False: a missing directory is an error that says how to get
    the same data back.
    """
    path = Path(path)
    if not path.exists() and (expect_hash is not None or not build_missing):
        same = (
            f" (a build with the same preset and options has the same content hash {expect_hash})"
            if expect_hash
            else ""
        )
        raise DatasetError(
            f"the dataset {path} this run depends on is gone. Rebuild the same data there{same}: "
            f"python tools/build_dataset.py --preset {preset} --out {path}; or pass --dataset"
        )
    if not path.exists():
        from dial_trl.benchmark.build import PRESETS, build_benchmark

        print(f"[data] {path} not found: building the '{preset}' benchmark there (first use)")
        build_benchmark(path, PRESETS[preset])
    bench = load_benchmark(path, image_keys)
    if bench.meta.get("kind", "highway_env") == "highway_env":  # our simulator builds: their content version too
        from dial_trl.benchmark.build import BENCHMARK_VERSION

        if bench.meta.get("benchmark_version") != BENCHMARK_VERSION:
            raise DatasetError(
                f"{path} was built by benchmark version {bench.meta.get('benchmark_version')}, this code builds "
                f"version {BENCHMARK_VERSION} (other episodes or raters); rebuild it into a new directory"
            )
    found = bench.meta.get("content_hash")
    if expect_hash is not None and found != expect_hash:
        raise DatasetError(
            f"{path} holds other data than this run was trained on (content hash {found}, the "
            f"checkpoint's is {expect_hash}); point --data.dataset (SFT) or --init.dataset (GRPO) at the original data"
        )
    return bench


def pool_held_out(bench: Benchmark) -> torch.Tensor:
    """Held-out mask [N] of the pool frames: the DIAL §4.1 hash split, scaled to the pool size (100 of 438)."""
    ids = bench.pool.frame_sequence_ids()
    n_held = held_out_count(len(set(ids)))
    mask = dict(zip(bench.pool.sequence_ids, held_out_mask(bench.pool.sequence_ids, n_held), strict=True))
    return torch.tensor([mask[s] for s in ids])


def intent_weights(intents: torch.Tensor, balance: float) -> torch.Tensor | None:
    """Per-frame sampling weights ∝ (frequency of the frame's intent)^−balance (None for 0: uniform frames).
    ``balance`` 1 makes every intent present equally likely per draw."""
    if balance == 0:
        return None
    counts = torch.bincount(intents.long(), minlength=int(intents.max()) + 1).double()
    return counts[intents.long()].pow(-balance)


def warmup_cosine(step: int, warmup: int, total: int, final_fraction: float = 0.1) -> float:
    """LR multiplier: linear warm-up to 1 over ``warmup`` steps, cosine decay to ``final_fraction`` at ``total``."""
    if step < warmup:
        return (step + 1) / max(warmup, 1)
    progress = min((step - warmup) / max(total - warmup, 1), 1.0)
    return final_fraction + (1 - final_fraction) * 0.5 * (1 + math.cos(math.pi * progress))


def _scalar(v: Any) -> float:
    return float(v.detach()) if torch.is_tensor(v) else float(v)


class MetricLogger:
    """Scalars to ``metrics.jsonl`` (always), W&B and the console.

    W&B runs offline unless ``WANDB_MODE`` says otherwise (``online`` is honoured; ``disabled`` or
    ``use_wandb=False`` turns it off). All metrics of one :meth:`log` call go to W&B in one committed row, so the
    synced history has every step (torchrl's ``log_scalar`` does not commit, which left one row per run). The run
    id is kept in ``<run_dir>/wandb_id``, so a resumed run continues the same W&B run; :meth:`close` writes a
    final summary.
    """

    def __init__(
        self,
        run_dir: Path,
        exp_name: str,
        config: dict[str, Any],
        *,
        use_wandb: bool = True,
        project: str = "dial_trl",
        entity: str = "",
        group: str = "",
        tags: tuple[str, ...] = (),
    ):
        self.path = run_dir / "metrics.jsonl"
        self.wandb = None
        self.mode = "disabled"
        mode = os.environ.get("WANDB_MODE", "")
        if use_wandb and mode != "disabled":
            from torchrl.record.loggers import WandbLogger

            offline = mode in ("", "offline", "dryrun")
            self.mode = "offline" if offline else mode
            os.environ["WANDB_MODE"] = self.mode
            os.environ.setdefault("WANDB_SILENT", "true")
            id_file = run_dir / "wandb_id"
            if not id_file.exists():
                import uuid

                atomic_write_text(id_file, uuid.uuid4().hex[:12])
            extra = {k: v for k, v in (("entity", entity), ("group", group), ("tags", list(tags))) if v}
            self.wandb = WandbLogger(
                exp_name=exp_name,
                offline=offline,
                save_dir=str(run_dir),
                project=project,
                config=config,
                log_env_packages=False,
                id=id_file.read_text().strip(),
                **extra,
            )
        self.t0 = time.time()

    def log(self, step: int, metrics: dict[str, float]) -> None:
        values = {k: _scalar(v) for k, v in metrics.items()}
        with self.path.open("a") as f:
            f.write(json.dumps({"step": step, "time_s": round(time.time() - self.t0, 2), **values}) + "\n")
        if self.wandb is not None:
            self.wandb.log_metrics(values, step=step)  # one row, committed

    def log_images(self, step: int, images: dict[str, str | Path], captions: dict[str, str] | None = None) -> None:
        """Log image files (figures, galleries) to W&B in one committed row; ``metrics.jsonl`` gets a row naming
        them. Nothing happens on W&B when it is off."""
        with self.path.open("a") as f:
            f.write(
                json.dumps(
                    {
                        "step": step,
                        "time_s": round(time.time() - self.t0, 2),
                        "images": {k: str(v) for k, v in images.items()},
                    }
                )
                + "\n"
            )
        if self.wandb is not None and images:
            import wandb

            captions = captions or {}
            self.wandb.experiment.log(
                {k: wandb.Image(str(v), caption=captions.get(k)) for k, v in images.items()}, step=step, commit=True
            )

    def close(self, summary: dict[str, Any] | None = None) -> None:
        if self.wandb is not None:
            import wandb

            if summary:
                self.wandb.experiment.summary.update({k: _scalar(v) for k, v in summary.items()})
            wandb.finish()
            self.wandb = None

    @property
    def wandb_dir(self) -> str | None:
        return str(self.path.parent / "wandb") if self.wandb is not None else None


def read_metrics(run_dir: str | Path) -> list[dict[str, float]]:
    path = Path(run_dir) / "metrics.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()] if path.exists() else []


def truncate_metrics(run_dir: Path, after_step: int) -> None:
    """On resume, drop rows logged after the checkpoint's step (they will be logged again); atomic."""
    rows = [r for r in read_metrics(run_dir) if r["step"] <= after_step]
    atomic_write_text(run_dir / "metrics.jsonl", "".join(json.dumps(r) + "\n" for r in rows))


def make_policy(model_config: dict[str, Any], normalizer: Normalizer) -> FlowPolicy:
    return FlowPolicy(
        normalizer,
        image_keys=tuple(model_config["image_keys"]),
        dim=model_config["dim"],
        encoder_depth=model_config["encoder_depth"],
        head_depth=model_config["head_depth"],
        heads=model_config["heads"],
        conditioning=model_config.get("conditioning", "additive"),  # checkpoints from before the option: additive
    )


def policy_from_checkpoint(path: str | Path) -> tuple[FlowPolicy, dict[str, Any]]:
    """Rebuild the policy (weights and normalisation statistics) from a recipe checkpoint."""
    payload = load_checkpoint(path)
    if "model" not in payload or "model_config" not in payload:
        raise CheckpointError(f"{path} is not a dial_trl policy checkpoint")
    policy = make_policy(payload["model_config"], Normalizer.identity())
    load_policy_state(policy, payload["model"], path)
    return policy, payload


def sft_dataset(payload: dict[str, Any]) -> tuple[str, str]:
    """(dataset directory, benchmark preset) an SFT checkpoint was trained on."""
    cfg = payload.get("config", {})
    data = cfg.get("data", cfg)  # grouped configs; a flat (older) one holds the fields at its top level
    return (
        str(payload.get("dataset", data.get("dataset"))),
        str(payload.get("dataset_preset", data.get("dataset_preset", "default"))),
    )


def checkpoint_dataset(payload: dict[str, Any]) -> str:
    """Benchmark directory a recipe checkpoint's policy belongs to: an SFT checkpoint's own; a GRPO checkpoint's
    ``--init.dataset`` when the run set one, else that of the SFT checkpoint it started from (GRPO checkpoints name
    their SFT checkpoint, not a dataset)."""
    if payload.get("kind") != "grpo":
        return sft_dataset(payload)[0]
    init = payload.get("config", {}).get("init", {})
    if init.get("dataset"):
        return str(init["dataset"])
    sft = payload.get("sft_checkpoint")
    if not sft or not Path(sft).is_file():
        raise CheckpointError(
            f"this GRPO checkpoint's SFT checkpoint {sft!r} is not there (a path relative to where the run started), "
            "and the run set no --init.dataset: run from that directory"
        )
    return sft_dataset(load_checkpoint(sft))[0]


def load_policy_state(policy: FlowPolicy, state: dict[str, Any], source: str | Path) -> None:
    """``load_state_dict`` with a one-line error when the checkpoint's model has another architecture."""
    try:
        policy.load_state_dict(state)
    except RuntimeError as err:
        first = str(err).splitlines()[1].strip() if "\n" in str(err) else str(err)
        raise CheckpointError(
            f"{source} holds a model of another architecture than this config builds "
            f"(--model.dim/encoder_depth/head_depth/heads and --data.image_keys must match it): "
            f"{first}"
        ) from err


def nonfinite_tensors(state: dict[str, Any]) -> list[str]:
    """Names of floating tensors with NaN or inf in a (nested) state dict."""
    bad = []

    def walk(prefix: str, v: Any) -> None:
        if torch.is_tensor(v):
            if v.is_floating_point() and not torch.isfinite(v).all():
                bad.append(prefix)
        elif isinstance(v, dict):
            for k, x in v.items():
                walk(f"{prefix}.{k}" if prefix else str(k), x)
        elif isinstance(v, list | tuple):
            for i, x in enumerate(v):
                walk(f"{prefix}[{i}]", x)

    walk("", state)
    return bad


def fit_normalizer(frames: Any) -> Normalizer:
    return Normalizer.fit(frames[keys.ACTION], frames[keys.STATE], frames[keys.INIT_SPEED])
