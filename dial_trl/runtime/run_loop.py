"""The skeleton every training recipe shares: run directory, strict resume, signals, checkpoints, shutdown.

A recipe builds its model, data and optimizer and writes its own step; :class:`TrainingRun` does the rest, the
same way for SFT and GRPO:

- :meth:`TrainingRun.open` — threads and seed; the run directory and its single-writer lock; on ``--run.resume``
  the last checkpoint, whose config is compared with this one *before* anything is written
  (:func:`dial_trl.runtime.run_dir.check_resume`); errors are one line (``[recipe] error: ...``) and exit status 1;
- :meth:`TrainingRun.validating` — a block whose data/checkpoint/config errors exit the same way;
- :meth:`TrainingRun.start` — writes the resolved config, the resume's overridden fields, the machine, truncates
  metrics to the checkpoint (a killed run's later rows are dropped) and opens the logger and progress bar; Ctrl-C
  from then on finishes the current step, checkpoints and exits with status 130 (:meth:`TrainingRun.step_done`);
- :meth:`TrainingRun.save` — atomic checkpoints that never replace a good one with non-finite weights;
- :meth:`TrainingRun.nan_stop` — stops on a non-finite loss or gradient, naming the last finite checkpoint;
- :meth:`TrainingRun.finish` — final summary, lock released.

Under torchrun (``dist``, :mod:`dial_trl.runtime.distributed`) rank 0 alone owns the run directory: it takes the lock,
writes the config, metrics, W&B and checkpoints; the other ranks read the resumed checkpoint, log nothing, wait
at a barrier after each checkpoint, and every rank stops together (a Ctrl-C or error on one is seen by all).
"""

from __future__ import annotations

import atexit
import contextlib
import signal
import sys
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any, NoReturn

import torch
from tqdm import tqdm

from dial_trl.data import DatasetError
from dial_trl.runtime.checkpoint import CheckpointError, load_checkpoint, nonfinite_tensors, save_checkpoint
from dial_trl.runtime.cli import memory_line, out_of_memory
from dial_trl.runtime.config import ConfigError, config_dict, flat_config, save_config, saved_config
from dial_trl.runtime.distributed import Distributed
from dial_trl.runtime.machine import record_machine
from dial_trl.runtime.metric_log import MetricLogger, check_wandb_mode, truncate_metrics
from dial_trl.runtime.run_dir import (
    CHECKPOINT_DIR,
    LAST,
    RunDirError,
    RunDirLock,
    check_resume,
    prepare_run_dir,
    record_changes,
)
from dial_trl.runtime.threads import configure_threads

#: The errors a recipe reports in one line before it has written anything.
RECIPE_ERRORS = (RunDirError, DatasetError, CheckpointError, ConfigError)


class TrainingRun:
    """One segment of a training run (a start or a resume); see the module doc. Attributes: ``run_dir``,
    ``last_path`` (``checkpoints/last.pt``), ``payload`` (the resumed checkpoint, or None), ``changes`` (fields
    overridden on resume), ``logger`` and ``bar`` (after :meth:`start`), ``saved_at`` (step of the last good
    checkpoint, or None)."""

    def __init__(
        self, name: str, cfg: Any, run_dir: Path, lock: RunDirLock | None, unit: str, *, dist: Distributed | None = None
    ) -> None:
        self.name, self.cfg, self.run_dir, self.lock, self.unit = name, cfg, run_dir, lock, unit
        self.dist = dist or Distributed()
        self.last_path = run_dir / CHECKPOINT_DIR / LAST
        self.payload: dict[str, Any] | None = None
        self.changes: dict[str, tuple[Any, Any]] = {}
        self.logger: MetricLogger | None = None
        self.bar: tqdm | None = None
        self.saved_at: int | None = None
        self._stop = False
        self.created = False  # this segment made the run directory (a failure before start() removes it again)

    @classmethod
    def open(
        cls,
        name: str,
        cfg: Any,
        *,
        default_dir: str,
        resume_overridable: Sequence[str],
        unit: str,
        dist: Distributed | None = None,
    ) -> TrainingRun:
        """Threads, seed, run directory (``cfg.run.dir`` or ``default_dir``) and, on resume, the checkpoint with
        its config checked against ``cfg`` (only ``resume_overridable`` fields named in
        ``cfg.run.resume_override`` may differ). Under torchrun (``dist``) rank 0 prepares the directory and the
        others learn whether it could."""
        dist = dist or Distributed()
        if cfg.run.wandb:
            check_wandb_mode()  # before anything is written: W&B itself fails only once the run's records exist
        configure_threads(cfg.run.threads)
        torch.manual_seed(cfg.seed)
        run_dir, lock, error = Path(cfg.run.dir or default_dir), None, None
        created = not run_dir.exists()
        if dist.is_main:
            try:
                run_dir, lock = prepare_run_dir(cfg.run.dir or default_dir, cfg.run.resume)
            except RunDirError as err:
                error = str(err)
        error = dist.broadcast_object(error)
        if error is not None:
            sys.exit(f"[{name}] error: {error}")
        run = cls(name, cfg, run_dir, lock, unit, dist=dist)
        run.created = created and dist.is_main
        if run.created:  # however this process ends before start() (any error, caught or not): no empty run left
            atexit.register(run.remove_if_untouched)
        if cfg.run.resume:
            with run.validating():
                run.payload = load_checkpoint(run.last_path)
                saved = saved_config(type(cfg), run.payload["config"])  # fields added since: as the run ran
                run.changes = check_resume(
                    flat_config(saved), flat_config(cfg), resume_overridable, cfg.run.resume_override
                )
        return run

    def fail(self, err: BaseException | str) -> NoReturn:
        self.close()
        self.remove_if_untouched()
        sys.exit(f"[{self.name}] error: {err}")

    def remove_if_untouched(self) -> None:
        """Remove the run directory this segment created when nothing was written into it yet: a failure during
        validation, or any error before :meth:`start` (a weights file that is not one, raised wherever it is
        found), leaves no empty run behind. Registered at exit by :meth:`open`; only empty directories go."""
        if not self.created or self.logger is not None:
            return
        if self.lock is not None:
            self.lock.release()
            self.lock = None
        for d in (self.run_dir / CHECKPOINT_DIR, self.run_dir):
            try:
                d.rmdir()  # only ever an empty directory
            except OSError:
                return

    @contextlib.contextmanager
    def validating(self) -> Iterator[None]:
        """Inside: a :data:`RECIPE_ERRORS` error, or memory a size option asks for that the machine does not have
        (e.g. ``--model.dim`` when the model is built), ends the recipe with one line."""
        try:
            yield
        except RECIPE_ERRORS as err:
            self.fail(err)
        except (MemoryError, RuntimeError) as err:
            if not out_of_memory(err):
                raise
            self.fail(memory_line(err))

    def start(self, at: int, *, total: int, desc: str, saved_at: int | None = None) -> MetricLogger:
        """Write the config and run records, open logger and progress bar at step ``at``, catch Ctrl-C (rank 0;
        the other ranks get a logger that drops everything and no progress bar)."""
        cfg = self.cfg
        self.saved_at = saved_at
        if not self.dist.is_main:
            signal.signal(signal.SIGINT, self._request_stop)
            self.logger = NullLogger()
            self.bar = tqdm(total=total, initial=at, disable=True)
            return self.logger
        save_config(cfg, self.run_dir / "config.json")
        record_changes(self.run_dir, at, self.changes)
        record_machine(self.run_dir, cfg.run.resume)
        truncate_metrics(self.run_dir, at if self.payload is not None else -1)  # a fresh start drops killed rows
        if self.payload is not None:
            print(f"[{self.name}] resumed {self.last_path} at {self.unit} {at}")
        self.logger = MetricLogger(
            self.run_dir,
            f"{self.name}-{cfg.run.exp_name}",  # an SFT and a GRPO run of one name apart in a W&B project
            config_dict(cfg),
            job_type=self.name,
            resumed_at=at if self.payload is not None else None,
            **cfg.run.logger_kwargs(),
        )
        signal.signal(signal.SIGINT, self._request_stop)  # finish the step, then checkpoint and exit
        self.bar = tqdm(total=total, initial=at, desc=desc, unit=self.unit, dynamic_ncols=True, mininterval=2.0)
        return self.logger

    def _request_stop(self, *_: Any) -> None:
        self._stop = True

    @property
    def stop_requested(self) -> bool:
        return self._stop

    def log(self, step: int, metrics: dict[str, Any]) -> None:
        """Log ``metrics`` of ``step`` (rank 0; under torchrun call it on every rank with values already reduced
        across ranks)."""
        if self.dist.is_main and self.logger is not None:
            self.logger.log(step, metrics)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
        if self.logger is not None:
            self.logger.close()

    def nan_stop(self, what: str, at: int, detail: str = "") -> NoReturn:
        self.close()
        kept = (
            f"The last checkpoint, with finite weights, is {self.last_path} ({self.unit} {self.saved_at})"
            if self.saved_at is not None
            else "No checkpoint was written before it"
        )
        sys.exit(
            f"[{self.name}] {what} at {self.unit} {at}{detail}; stopped before it could reach a checkpoint. {kept}."
        )

    def check_finite(self, at: int, **values: torch.Tensor) -> None:
        """Stop (:meth:`nan_stop`) when a loss or gradient norm is NaN or infinite."""
        for what, v in values.items():
            if not torch.isfinite(v):
                self.nan_stop(f"non-finite {what}", at, f" ({float(v)})")

    def save(self, path: Path, payload: Callable[[], dict[str, Any]], *, at: int, finite: dict[str, Any]) -> Path:
        """Checkpoint ``payload()`` at ``path`` atomically, after checking ``finite`` (e.g. model and optimizer
        state) holds no NaN/inf — a broken state never replaces a good checkpoint. A full disk ends the run with
        the previous checkpoint intact."""
        bad = nonfinite_tensors(finite)
        if bad:
            self.nan_stop(f"non-finite values in {', '.join(bad[:3])}{' ...' if len(bad) > 3 else ''}", at)
        error = None
        if self.dist.is_main:
            try:
                save_checkpoint(path, payload())
            except CheckpointError as err:
                error = err
        if self.dist.enabled:
            error = self.dist.broadcast_object(None if error is None else str(error))
        if error is not None:
            self.fail(error)
        if path == self.last_path:
            self.saved_at = at
        return path

    def step_done(self, at: int, *, every: int, total: int, checkpoint: Callable[[int], Any]) -> None:
        """After step ``at``: checkpoint every ``every`` steps, at the end and on Ctrl-C (then exit 130). Under
        torchrun a stop requested on any rank stops every rank at the same step."""
        if self.dist.enabled:
            self._stop = self.dist.any(self._stop)
        if at % every == 0 or at == total or self._stop:
            checkpoint(at)
        if self._stop:
            self.close()
            print(
                f"[{self.name}] interrupted at {self.unit} {at}; resumable checkpoint {self.last_path} "
                "(rerun with the same options and --run.resume true)"
            )
            sys.exit(130)

    def finish(self, summary: dict[str, Any]) -> None:
        if self.bar is not None:
            self.bar.close()
        if self.logger is not None:
            self.logger.close(summary=summary)
        if self.lock is not None:
            self.lock.release()


class NullLogger:
    """What ranks other than 0 log to: nothing."""

    def log(self, step: int, metrics: dict[str, Any]) -> None:
        pass

    def log_images(self, step: int, images: dict, captions: dict | None = None) -> None:
        pass

    def close(self, summary: dict[str, Any] | None = None) -> None:
        pass
