"""Numerical precision of the network: fp32, or bf16 matmuls with every probability in fp32 (not in DIAL).

``bf16`` runs the policy's encoder, flow head and intent classifier under ``torch.autocast(dtype=bfloat16)`` —
the matmuls and convolutions, which are most of the compute on a GPU — and hands every output back as float32.
Everything downstream stays float32: the CFG combination v_null + w (v_c - v_null), the sampler's step means and
standard deviations, every per-step and path log-probability, the GRPO ratio and its clipping, the k3 term, the
flow-matching and intent losses and the RFS. This is the known failure of flow-GRPO ports avoided: a log-prob
computed in bf16 (8 significant bits) makes exp(log p_new - log p_old) of identical chains differ from 1, and
the clipped ratio then sees noise instead of the policy change. The weights, gradients and Adam moments are
float32 in both modes; a checkpoint is the same either way and loads into either.

What remains is that sampling and replay evaluate the bf16 network on differently shaped batches (one step at a
time vs all steps at once), which may round differently; the replay check's tolerance under bf16 is measured in
``tests/policy/test_precision.py``.

torch is imported where it is used: :mod:`dial_trl.runtime.config` reads :data:`PRECISIONS` before a recipe sets the
OpenMP wait policy (:mod:`dial_trl.runtime.threads`).
"""

from __future__ import annotations

import contextlib
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import torch

PRECISIONS = ("fp32", "bf16")
#: The recipes' help for their ``--precision`` option.
PRECISION_HELP = (
    "network matmuls: fp32, or bf16 under autocast with every log-prob, ratio, loss and the RFS in fp32 "
    "(dial_trl/precision.py); pays off on GPUs, slower on CPUs without bf16 units (~7x on the 2-core AMD EPYC)"
)


def check_precision(precision: str) -> str:
    if precision not in PRECISIONS:
        raise ValueError(f"precision {precision!r}: one of {PRECISIONS}")
    return precision


def autocast(device: torch.device | str, precision: str) -> contextlib.AbstractContextManager:
    """The autocast context of ``precision`` on ``device`` (a no-op for fp32)."""
    import torch

    if check_precision(precision) == "fp32":
        return contextlib.nullcontext()
    device_type = torch.device(device).type
    return torch.autocast(device_type=device_type, dtype=torch.bfloat16)
