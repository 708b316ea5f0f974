"""Scalars to ``metrics.jsonl`` (always), W&B offline through TorchRL's ``WandbLogger``, and the console."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any

import torch

from dial_trl.files import atomic_write_text

#: The values of ``WANDB_MODE`` W&B accepts ("" is unset: offline here).
WANDB_MODES = ("online", "offline", "dryrun", "disabled", "shared", "run")


def check_wandb_mode() -> str:
    """``WANDB_MODE`` if W&B accepts it; a one-line ``ValueError`` otherwise, raised before a run writes anything
    (W&B itself fails only when it starts, after the run's records were written)."""
    mode = os.environ.get("WANDB_MODE", "")
    if mode and mode not in WANDB_MODES:
        raise ValueError(
            f"WANDB_MODE={mode!r} is not a W&B mode: use offline (the default), online or disabled "
            "(or --run.wandb false)"
        )
    return mode


def _scalar(v: Any) -> float:
    return float(v.detach()) if torch.is_tensor(v) else float(v)


class MetricLogger:
    """Scalars to ``metrics.jsonl`` (always), W&B and the console.

    W&B runs offline unless ``WANDB_MODE`` says otherwise (``online`` is honoured; ``disabled`` or
    ``use_wandb=False`` turns it off). All metrics of one :meth:`log` call go to W&B in one committed row, so the
    synced history has every step (torchrl's ``log_scalar`` does not commit, which left one row per run), and
    W&B's own step axis ``_step`` is the run's step, not a per-process counter.

    Resuming: the run id is kept in ``<run_dir>/wandb_id``, so every segment of a resumed run writes the same W&B
    run, its ``_step`` continuing from the checkpoint (``resumed_at``, recorded in the run's config as
    ``resumed_at_step``). Offline, W&B writes each segment to its own ``wandb/offline-run-<time>-<id>`` folder
    and marks none of them resumed (that flag is the server's answer); ``wandb sync <run_dir>/wandb/offline-run-*``
    uploads them in order into one run (``resume="allow"``). Rows a killed segment logged after its last
    checkpoint are logged again by the resumed one with the same values (resumes are bit-exact); W&B keeps the
    first. :meth:`close` writes a final summary.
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
        resumed_at: int | None = None,
    ):
        self.path = run_dir / "metrics.jsonl"
        self.wandb = None
        self.mode = "disabled"
        mode = check_wandb_mode() if use_wandb else ""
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
            if resumed_at is not None:
                self.wandb.experiment.config.update({"resumed_at_step": int(resumed_at)}, allow_val_change=True)
        self.t0 = time.time()

    def log(self, step: int, metrics: dict[str, float]) -> None:
        values = {k: _scalar(v) for k, v in metrics.items()}
        with self.path.open("a") as f:
            f.write(json.dumps({"step": step, "time_s": round(time.time() - self.t0, 2), **values}) + "\n")
        if self.wandb is not None:
            # W&B's step is ours (override_global_step), so a resumed segment continues the run's _step axis
            self.wandb.log_metrics(values, step=step, override_global_step=True)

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
    """The rows of ``<run_dir>/metrics.jsonl``. A half-written last line (a kill or a full disk while logging) is
    dropped — :func:`truncate_metrics` then rewrites the file whole on resume; a damaged line before the last is a
    :class:`ValueError` naming it."""
    path = Path(run_dir) / "metrics.jsonl"
    if not path.exists():
        return []
    text = path.read_text()
    lines = [(i, line) for i, line in enumerate(text.splitlines(), 1) if line.strip()]
    rows = []
    for n, (i, line) in enumerate(lines):
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError as err:
            if n == len(lines) - 1 and not text.endswith("\n"):
                break  # the last line was being written
            raise ValueError(f"{path}: line {i} is not a JSON row ({err.msg}); the file was damaged") from None
    return rows


def truncate_metrics(run_dir: Path, after_step: int) -> None:
    """On resume, drop rows logged after the checkpoint's step (they will be logged again); atomic."""
    rows = [r for r in read_metrics(run_dir) if r["step"] <= after_step]
    atomic_write_text(run_dir / "metrics.jsonl", "".join(json.dumps(r) + "\n" for r in rows))
