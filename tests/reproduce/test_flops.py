"""dial_trl.reproduce.flops: the matrix products a workload dispatches, and their plain-matmul time."""

import pytest
import torch
import torch.nn.functional as F
from torch.utils.flop_counter import FlopCounterMode

from dial_trl.reproduce import flops
from dial_trl.reproduce.flops import MatmulCall, matmul_seconds, record_matmuls, total_flops


def test_a_linear_layer_and_a_bmm_are_recorded_forward_and_backward_with_their_layouts():
    torch.manual_seed(0)
    lin = torch.nn.Linear(32, 64)
    x = torch.randn(10, 7, 32, requires_grad=True)

    def work():
        y = lin(x)
        torch.bmm(y, y.transpose(1, 2)).sum().backward()

    calls = record_matmuls(work)
    # by hand: y = x·Wᵀ + b (addmm, W stored [64, 32] so Wᵀ is a transposed view), z = y·yᵀ; backward: the two bmm
    # gradients of z, then dx = dy·W and dW = dyᵀ·x (dyᵀ a transposed view)
    assert calls == [
        MatmulCall("mm", ((70, 32), False), ((32, 64), True), (64,)),
        MatmulCall("bmm", ((10, 7, 64), False), ((10, 64, 7), True)),
        MatmulCall("bmm", ((10, 64, 7), True), ((10, 7, 7), False)),
        MatmulCall("bmm", ((10, 7, 7), False), ((10, 7, 64), False)),
        MatmulCall("mm", ((70, 64), False), ((64, 32), False)),
        MatmulCall("mm", ((64, 70), True), ((70, 32), False)),
    ]
    with FlopCounterMode(display=False) as counter:
        work()
    assert total_flops(calls) == counter.get_total_flops() == 2 * (3 * 70 * 32 * 64 + 3 * 10 * 7 * 64 * 7)


def test_cpu_attention_counts_its_products_which_older_torch_counters_miss():
    q = torch.randn(3, 4, 20, 32, requires_grad=True)
    k = torch.randn(3, 4, 18, 32, requires_grad=True)

    def work():
        F.scaled_dot_product_attention(q, k, k).sum().backward()

    calls = record_matmuls(work)
    assert all(c.op == "bmm" and c.a[0][0] == 12 for c in calls)
    # forward Q·Kᵀ and A·V, backward dV, dA, dQ, dK: six products of 12 × 20 × 18 × 32 multiply-adds each
    assert total_flops(calls) == 6 * 2 * 12 * 20 * 18 * 32
    with FlopCounterMode(display=False) as counter:
        work()
    # torch 2.11's counter has no formula for the CPU kernels (0); torch 2.15's counts them as the GPU kernels,
    # with the backward's recomputation of Q·Kᵀ as a seventh product
    assert counter.get_total_flops() in (0, 7 * 2 * 12 * 20 * 18 * 32)


def test_matmul_seconds_times_each_distinct_product_on_operands_of_its_shapes_and_layouts(monkeypatch):
    seen = []
    real_mm, real_addmm = torch.mm, torch.addmm

    def mm(a, b):
        seen.append(("mm", tuple(a.shape), a.stride(), tuple(b.shape), b.stride()))
        return real_mm(a, b)

    def addmm(bias, a, b):
        seen.append(("addmm", tuple(bias.shape), tuple(a.shape), tuple(b.shape), b.stride()))
        return real_addmm(bias, a, b)

    monkeypatch.setattr(torch, "mm", mm)
    monkeypatch.setattr(torch, "addmm", addmm)
    plain = MatmulCall("mm", ((5, 3), False), ((3, 4), True))
    biased = MatmulCall("mm", ((5, 3), False), ((3, 4), False), (4,))
    assert matmul_seconds([plain, biased, plain, plain], repeats=2, min_seconds=0) > 0
    # one warm-up + 2 timed calls per distinct product, however often it occurs
    assert seen == [("mm", (5, 3), (3, 1), (3, 4), (1, 3))] * 3 + [("addmm", (4,), (5, 3), (3, 4), (4, 1))] * 3
    # a product of microseconds is timed over many calls until min_seconds have passed
    seen.clear()
    matmul_seconds([plain], repeats=1, min_seconds=0.01)
    assert len(seen) > 10
    with pytest.raises(ValueError, match="repeats must be >= 1"):
        matmul_seconds([plain], repeats=0)


def test_a_transposed_operand_is_made_transposed():
    t = flops._make(((2, 6, 4), True), torch.float32)
    assert t.shape == (2, 6, 4) and flops._transposed(t) and not flops._transposed(t.contiguous())
