"""The matrix products a workload runs, and how long they take as plain matmuls: the reference for "reaches x× the
matmul FLOP/s of its shapes" (a speed target of reports/perf.md; ``tools/bench_actor.py``).

:func:`record_matmuls` runs a workload once and records, at the dispatcher (so the backward pass is included),
every ``mm``, ``addmm``, ``bmm`` and ``baddbmm`` with its operand shapes and memory layouts, and the batched
products inside each CPU flash-attention call: ``Q·Kᵀ`` and ``A·V`` forward, and the four of its backward that
``torch.utils.flop_counter`` counts for the GPU kernels (``dV = Aᵀ·dO``, ``dA = dO·Vᵀ``, ``dQ = dS·K``,
``dK = dSᵀ·Q``). PyTorch's ``FlopCounterMode`` in torch 2.11 has no formula for the CPU attention kernels and
counts them as zero (torch 2.15's counts them, with the backward's recomputation of ``Q·Kᵀ`` as a seventh
product); here they count as six products, the GPU formula of torch 2.11, so figures compare across the admitted
torch range. A product of ``[b, m, k] × [b, k, n]`` is ``2·b·m·k·n`` FLOPs.
Convolutions are not recorded (in the flow policy, its image tokenizer: about 0.1% of a replay's FLOPs).

:func:`matmul_seconds` times each distinct product as a plain call of the same op on fresh operands of the same
shapes and layouts (a transposed operand stays transposed; at least ``repeats`` calls and ``min_seconds``), and
sums over the recorded calls. For a
workload that took ``t`` seconds, ``matmul_seconds(calls) / t`` is the fraction of its time its matrix products
would need alone — the same number as its FLOP/s over its shapes' plain-matmul FLOP/s; what is missing to 1 is
everything else it does (element-wise work, softmax, copies, the attention kernels' overhead on short sequences).
"""

from __future__ import annotations

import dataclasses
import time
from collections import Counter
from collections.abc import Callable
from typing import Any

import torch
from torch.utils._python_dispatch import TorchDispatchMode

aten = torch.ops.aten

#: (rows, cols) of one matrix operand and whether it is stored transposed (column-major)
Operand = tuple[tuple[int, ...], bool]


@dataclasses.dataclass(frozen=True)
class MatmulCall:
    """One matrix product: ``op`` is ``"mm"`` or ``"bmm"``; ``a`` × ``b`` with shapes ``[(batch,) m, k]`` and
    ``[(batch,) k, n]``; ``bias`` for ``addmm`` / ``baddbmm`` (the shape of the added tensor, ``None`` if none)."""

    op: str
    a: Operand
    b: Operand
    bias: tuple[int, ...] | None = None

    @property
    def flops(self) -> int:
        (*batch, m, k), (*_, n) = self.a[0], self.b[0]
        return 2 * (batch[0] if batch else 1) * m * k * n


def _transposed(t: torch.Tensor) -> bool:
    """Whether the last two dims of ``t`` are stored column-major (a ``.t()`` / ``.mT`` view of a dense tensor)."""
    return t.dim() >= 2 and t.shape[-1] > 1 and t.shape[-2] > 1 and t.stride(-2) == 1 and t.stride(-1) >= t.shape[-2]


def _operand(t: torch.Tensor) -> Operand:
    return tuple(t.shape), _transposed(t)


def _bmm(b: int, m: int, k: int, n: int) -> MatmulCall:
    return MatmulCall("bmm", ((b, m, k), False), ((b, k, n), False))


def _attention_calls(q: torch.Tensor, k: torch.Tensor, backward: bool) -> list[MatmulCall]:
    """The products of one attention call with ``q`` [B, H, L, d] and ``k`` [B, H, S, d] (``v`` as ``k``)."""
    bh, length, s, d = q.shape[0] * q.shape[1], q.shape[2], k.shape[2], q.shape[3]
    if not backward:
        return [_bmm(bh, length, d, s), _bmm(bh, length, s, d)]  # scores = Q·Kᵀ, out = A·V
    # dV = Aᵀ·dO, dA = dO·Vᵀ, dQ = dS·K, dK = dSᵀ·Q
    return [_bmm(bh, s, length, d), _bmm(bh, length, d, s), _bmm(bh, length, s, d), _bmm(bh, s, length, d)]


_ATTENTION = {
    "_scaled_dot_product_flash_attention_for_cpu": False,
    "_scaled_dot_product_flash_attention_for_cpu_backward": True,
}


class _Recorder(TorchDispatchMode):
    def __init__(self) -> None:
        super().__init__()
        self.calls: list[MatmulCall] = []

    def __torch_dispatch__(
        self, func: torch._ops.OpOverload, types: Any, args: tuple = (), kwargs: dict | None = None
    ) -> Any:
        kwargs = kwargs or {}
        packet = func.overloadpacket
        if packet in (aten.mm, aten.bmm):
            self.calls.append(MatmulCall(packet.__name__, _operand(args[0]), _operand(args[1])))
        elif packet in (aten.addmm, aten.baddbmm):
            self.calls.append(
                MatmulCall(packet.__name__[3:], _operand(args[1]), _operand(args[2]), tuple(args[0].shape))
            )
        elif packet.__name__ in _ATTENTION:
            backward = _ATTENTION[packet.__name__]
            q, k = (args[1], args[2]) if backward else (args[0], args[1])  # backward: (grad_out, q, k, v, …)
            self.calls.extend(_attention_calls(q, k, backward))
        return func(*args, **kwargs)


def record_matmuls(fn: Callable[[], Any]) -> list[MatmulCall]:
    """Run ``fn()`` once and return every matrix product it dispatched, in order (see the module docstring)."""
    with _Recorder() as rec:
        fn()
    return rec.calls


def total_flops(calls: list[MatmulCall]) -> int:
    return sum(c.flops for c in calls)


def _make(operand: Operand, dtype: torch.dtype) -> torch.Tensor:
    shape, transposed = operand
    if not transposed:
        return torch.randn(shape, dtype=dtype)
    return torch.randn((*shape[:-2], shape[-1], shape[-2]), dtype=dtype).transpose(-1, -2)


def matmul_seconds(
    calls: list[MatmulCall], *, repeats: int = 1, min_seconds: float = 0.05, dtype: torch.dtype = torch.float32
) -> float:
    """Seconds the recorded ``calls`` take as plain matmuls: each distinct call is run once to warm up, then timed
    over at least ``repeats`` calls and at least ``min_seconds`` (so that products of microseconds are not read
    off one call), on fresh operands of its shapes and layouts; its mean counts once per occurrence."""
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    total = 0.0
    with torch.no_grad():
        for call, count in Counter(calls).items():
            operands = [_make(call.a, dtype), _make(call.b, dtype)]
            if call.bias is None:
                op = torch.mm if call.op == "mm" else torch.bmm
            else:
                op = torch.addmm if call.op == "mm" else torch.baddbmm
                operands.insert(0, torch.randn(call.bias, dtype=dtype))
            op(*operands)
            runs, t0 = 0, time.perf_counter()
            while runs < repeats or time.perf_counter() - t0 < min_seconds:
                op(*operands)
                runs += 1
            total += count * (time.perf_counter() - t0) / runs
    return total
