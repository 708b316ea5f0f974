"""Multi-process training with ``torch.distributed``, launched by ``torchrun``.

``python recipes/sft.py`` is one process; ``torchrun --standalone --nproc_per_node N recipes/sft.py`` is N
processes, one per GPU (or N CPU processes), each a *rank*. :func:`init_distributed` reads torchrun's environment
(``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``) and joins the process group — gloo on CPU, NCCL on CUDA — with a
collective timeout, so a rank that dies takes the job down with an error instead of a hang. Without torchrun it
returns the single-process context, and nothing below changes what a single process computes.

What the recipes shard and what they replicate:

- every rank holds the whole model and optimizer, the same data tables, and draws the *global* batch's indices
  and randomness from the same seeded streams, keeping only its own contiguous slice — so for a fixed global
  batch the update is the single-process update up to the floating-point order of the all-reduce, at any world
  size, and the RNG state saved in a checkpoint is the same on every rank (a run resumes at another world size);
- SFT averages gradients with DDP (equal per-rank batches). GRPO (a scene group never spans two ranks; each
  minibatch is a set of whole groups of the global batch, so a rank may hold more or fewer of them, or none)
  weights each rank's loss by its share of the minibatch and sums the gradients with one all-reduce
  (:meth:`Distributed.sum_gradients`);
- rank 0 alone writes the run directory (config, metrics, W&B, checkpoints); the evaluation is sharded: each
  rank decodes its contiguous share of the pool frames and the decodes are gathered, so every rank computes the
  single-process metrics (to float round-off: the decode batches are cut differently);
- the training metrics of a step are averaged over ranks before they are logged.
"""

from __future__ import annotations

import dataclasses
import datetime
import os
import sys
from collections.abc import Iterable, Mapping
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import torch

# torch is imported where it is used: dial_trl.runtime.config reads the constants below before a recipe has set the
# OpenMP wait policy (dial_trl/runtime/threads.py), which must happen before torch loads.
DEVICES = ("auto", "cpu", "cuda")
DEFAULT_TIMEOUT_S = 1800.0  # a rank evaluating while the others wait must not trip it


def resolve_device(name: str) -> torch.device:
    """``auto``: CUDA when available, else CPU; ``cuda`` without a GPU is an error."""
    import torch

    if name not in DEVICES:
        raise ValueError(f"device {name!r}: one of {DEVICES}")
    if name == "cuda" and not torch.cuda.is_available():
        raise RuntimeError("--run.device cuda: no CUDA device is visible (torch.cuda.is_available() is False)")
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


@dataclasses.dataclass(frozen=True)
class Distributed:
    """This process's place in the job. The default is a single process on CPU."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = dataclasses.field(default_factory=lambda: __import__("torch").device("cpu"))

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def shard(self, global_size: int, what: str = "global batch size") -> slice:
        """This rank's contiguous slice of ``global_size`` items; ``global_size`` must divide evenly."""
        if global_size % self.world_size:
            raise ValueError(
                f"{what} {global_size} is not divisible by the {self.world_size} processes; "
                f"choose a multiple of {self.world_size}"
            )
        per = global_size // self.world_size
        return slice(self.rank * per, (self.rank + 1) * per)

    def barrier(self) -> None:
        import torch

        if self.enabled:
            torch.distributed.barrier()

    def mean(self, metrics: Mapping[str, float | torch.Tensor]) -> dict[str, float]:
        """Each value averaged over ranks (one all-reduce)."""
        return {k: v / self.world_size for k, v in self.sum(metrics).items()}

    def sum(self, metrics: Mapping[str, float | torch.Tensor]) -> dict[str, float]:
        """Each value summed over ranks (one all-reduce), e.g. shares of a mean weighted by each rank's part."""
        import torch

        names = list(metrics)
        vals = torch.tensor([float(metrics[k]) for k in names], dtype=torch.float64)
        if self.enabled:
            vals = vals.to(self.device)
            torch.distributed.all_reduce(vals)
            vals = vals.cpu()
        return dict(zip(names, vals.tolist(), strict=True))

    def max(self, value: float) -> float:
        """The largest ``value`` over ranks."""
        import torch

        if not self.enabled:
            return value
        t = torch.tensor([float(value)], dtype=torch.float64, device=self.device)
        torch.distributed.all_reduce(t, op=torch.distributed.ReduceOp.MAX)
        return float(t.item())

    def sum_gradients(self, parameters: Iterable[torch.nn.Parameter]) -> None:
        """Sum every parameter's gradient over ranks, in place (one all-reduce of the flattened gradients).

        For losses a rank has already weighted by its share of the global batch, so that the sum is the
        single-process gradient even when the ranks hold unequal parts of it (GRPO's group-atomic minibatches).
        A rank without a gradient for a parameter (it held no sample of the minibatch) adds zeros; a parameter no
        rank has a gradient for keeps none, as in one process (Adam skips it rather than decaying its moments).
        """
        import torch

        params = list(parameters)
        if not self.enabled or not params:
            return
        has = torch.tensor([p.grad is not None for p in params], dtype=torch.float32, device=self.device)
        torch.distributed.all_reduce(has)
        used = [p for p, h in zip(params, has.tolist(), strict=True) if h > 0]
        if not used:
            return
        flat = torch.cat([(p.grad if p.grad is not None else torch.zeros_like(p)).reshape(-1) for p in used])
        torch.distributed.all_reduce(flat)
        offset = 0
        for p in used:
            n = p.numel()
            p.grad = flat[offset : offset + n].view_as(p).clone()
            offset += n

    def rows(self, n: int) -> slice:
        """This rank's contiguous share of ``n`` rows (the first ``n % world_size`` ranks take one more)."""
        per, extra = divmod(n, self.world_size)
        start = self.rank * per + min(self.rank, extra)
        return slice(start, start + per + (self.rank < extra))

    def gather_rows(self, local: torch.Tensor) -> torch.Tensor:
        """The ranks' :meth:`rows` results concatenated in rank order, on every rank (CPU)."""
        import torch

        if not self.enabled:
            return local
        parts = [None] * self.world_size
        torch.distributed.all_gather_object(parts, local.cpu())
        return torch.cat(parts)

    def any(self, flag: bool) -> bool:
        """True on every rank when ``flag`` is True on any (a stop request, a non-finite value)."""
        import torch

        if not self.enabled:
            return flag
        t = torch.tensor([1.0 if flag else 0.0], device=self.device)
        torch.distributed.all_reduce(t)
        return bool(t.item() > 0)

    def broadcast_object(self, obj: object) -> object:
        """Rank 0's ``obj`` on every rank."""
        import torch

        if not self.enabled:
            return obj
        box = [obj]
        torch.distributed.broadcast_object_list(box, src=0)
        return box[0]


def die_with_launcher() -> bool:
    """Ask the kernel to send this process SIGTERM when its parent (torchrun's agent) dies (Linux
    ``prctl(PR_SET_PDEATHSIG)``; elsewhere nothing happens and False is returned).

    torchrun starts its ranks in their own sessions, so killing the launcher's process group (a scheduler
    cancelling the job, ``kill -9 -PGID``) once left them running as orphans that held the run directory's lock and
    finished the run. With this a rank ends as it would on SIGTERM: its last checkpoint stays intact and the next
    resume takes over its stale lock. A launcher already gone when this is called ends the rank at once."""
    import ctypes
    import signal

    if not sys.platform.startswith("linux"):
        return False
    parent = os.getppid()
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(1, int(signal.SIGTERM), 0, 0, 0) != 0:  # 1 = PR_SET_PDEATHSIG
            return False
    except (OSError, AttributeError):
        return False
    if os.getppid() != parent:  # the launcher died between the two calls
        os.kill(os.getpid(), signal.SIGTERM)
    return True


def init_distributed(device: str = "auto", *, timeout_s: float = DEFAULT_TIMEOUT_S) -> Distributed:
    """Join torchrun's process group (gloo on CPU, NCCL on CUDA; one GPU per local rank), or the single-process
    context when not launched by torchrun."""
    import torch

    world = int(os.environ.get("WORLD_SIZE", "1"))
    dev = resolve_device(device)
    if world <= 1:
        return Distributed(device=dev)
    rank, local = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
    die_with_launcher()
    if dev.type == "cuda":
        if local >= torch.cuda.device_count():
            raise RuntimeError(
                f"local rank {local} has no GPU ({torch.cuda.device_count()} visible): one process per GPU"
            )
        torch.cuda.set_device(local)
        dev = torch.device("cuda", local)
    if not torch.distributed.is_initialized():
        torch.distributed.init_process_group(
            "nccl" if dev.type == "cuda" else "gloo", timeout=datetime.timedelta(seconds=timeout_s)
        )
    return Distributed(rank=rank, world_size=world, local_rank=local, device=dev)


def shutdown(ctx: Distributed) -> None:
    """Leave the process group: a barrier first, then destroy it.

    Without the barrier a gloo rank could hang at exit (seen once in the SFT exactness test): its communication
    thread was still releasing the last collective's Python-owned tensors, which needs the GIL, while the main
    thread, holding the GIL, destroyed the process group and waited for that thread. After a barrier the last
    work on the thread is the barrier's own, whose tensors Python never saw. Release every object that holds
    the group first (a ``DistributedDataParallel`` wrapper's reducer does): otherwise the group is destroyed when
    that object is freed, outside this barrier, and the same hang can happen there (seen in the SFT recipe until
    it deleted its DDP wrapper before calling this)."""
    import torch

    if ctx.enabled and torch.distributed.is_initialized():
        torch.distributed.barrier()
        torch.distributed.destroy_process_group()
