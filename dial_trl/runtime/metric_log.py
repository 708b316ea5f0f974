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
    ``use_wandb=False`` turns it off), and silently unless ``WANDB_SILENT`` says otherwise; both are passed to
    ``wandb.init`` as arguments, so the process environment is left as it was. All metrics of one :meth:`log` call
    go to W&B in one committed row, so the synced history has every step (torchrl's ``log_scalar`` does not commit,
    which left one row per run), and W&B's own step axis ``_step`` is the run's step, not a per-process counter.
    ``job_type`` (the recipe: ``sft``, ``grpo``) is W&B's, and ``exp_name`` is the run's name in W&B (the recipes
    pass ``<recipe>-<exp_name>``, so an SFT and a GRPO run of one name stay apart in a project).

    Resuming: the run id is kept in ``<run_dir>/wandb_id``, so every segment of a resumed run writes the same W&B
    run (a fresh start always draws a new id: a segment killed before its first checkpoint is another training),
    its ``_step`` continuing from the checkpoint (``resumed_at``, recorded in the run's config as
    ``resumed_at_step``). Offline, W&B writes each segment to its own ``wandb/offline-run-<time>-<id>`` folder
    and marks none of them resumed (that flag is the server's answer); ``wandb sync <run_dir>/wandb/offline-run-*``
    uploads them in order into one run (``resume="allow"``). W&B buffers what it writes and has no public flush, so
    a segment killed with SIGKILL may have lost rows that ``metrics.jsonl`` (written line by line) holds, back past
    its last checkpoint; a resumed segment therefore first logs again every row of ``metrics.jsonl`` up to
    ``resumed_at`` (the rows the run kept), and W&B's history is never behind ``metrics.jsonl`` at a resume point.
    Rows that reached W&B twice carry the same values (resumes are bit-exact); W&B keeps the first. :meth:`close`
    writes a final summary.

    Why no trackio backend (LeRobot 0.7's wandb-compatible local logger) yet: trackio keeps every run in one SQLite
    database under the Hugging Face cache, whose directory it fixes from ``HF_HOME`` when it is imported, so a run
    directory would no longer hold its own history (and setting the variable for it is the process-wide side effect
    this logger avoids); it is also not in the lowest admitted stack. ``metrics.jsonl`` is the run's own record.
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
        job_type: str = "",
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
            id_file = run_dir / "wandb_id"
            if resumed_at is None or not id_file.exists():  # a fresh start is a new training: a new W&B run
                import uuid

                atomic_write_text(id_file, uuid.uuid4().hex[:12])
            extra = {
                k: v
                for k, v in (("entity", entity), ("group", group), ("tags", list(tags)), ("job_type", job_type))
                if v
            }
            if "WANDB_SILENT" not in os.environ:
                import wandb

                extra["settings"] = wandb.Settings(silent=True)
            # offline=False: torchrl's own offline switch sets WANDB_MODE for the whole process; the mode goes to
            # wandb.init instead
            self.wandb = WandbLogger(
                exp_name=exp_name,
                offline=False,
                mode=self.mode,
                save_dir=str(run_dir),
                project=project,
                config=config,
                log_env_packages=False,
                id=id_file.read_text().strip(),
                **extra,
            )
            if resumed_at is not None:
                self.wandb.experiment.config.update({"resumed_at_step": int(resumed_at)}, allow_val_change=True)
                self._replay(resumed_at)
        self.t0 = time.time()

    def _replay(self, resumed_at: int) -> None:
        """Log to W&B again the scalar rows of ``metrics.jsonl`` up to ``resumed_at`` (class doc)."""
        for row in read_metrics(self.path.parent):
            if row.get("step", resumed_at + 1) > resumed_at:
                continue
            values = {k: v for k, v in row.items() if k not in ("step", "time_s") and isinstance(v, int | float)}
            if values:
                self.wandb.log_metrics(values, step=int(row["step"]), override_global_step=True)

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
