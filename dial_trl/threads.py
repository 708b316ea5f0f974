"""CPU thread policy: how many intra-op threads torch uses and how idle OpenMP threads wait.

Measured on the project's 2-core machines (``tools/bench_threads.py``; figures in ``reports/perf.md``): with
libgomp's default wait policy, idle OpenMP threads spin, so beside one other CPU-bound process a 2-thread training
step runs at about a third of its idle speed, and beside two at a thirtieth; every parallel region waits for a
thread that is spinning or descheduled. With ``OMP_WAIT_POLICY=PASSIVE`` idle threads sleep at once: the same
2-thread step keeps about 0.6 of its idle speed beside one or two neighbours, for about 7% of idle speed, and stays
faster than one thread idle (1.5x) and beside two neighbours. One thread never loses speed beside one neighbour
but is 1.5x slower on an idle machine. So the default is 2 intra-op threads with the passive wait policy. Both
choices are fixed numbers, never derived from the load at start: the thread count changes float reduction order,
and a run must not depend on what else the machine was doing.

The knobs: every recipe's ``--threads N`` (default :data:`DEFAULT_THREADS`), and the ``OMP_WAIT_POLICY``
environment variable, which OpenMP reads once, when torch is first imported: :func:`set_wait_policy` sets it
(without overriding a value the user set) and must run before ``import torch``.
"""

from __future__ import annotations

import os
import sys
import warnings

#: Intra-op threads per process (see module doc for the measurement behind it).
DEFAULT_THREADS = 2
#: OpenMP wait policy for idle worker threads: sleep, never spin.
DEFAULT_WAIT_POLICY = "PASSIVE"


def set_wait_policy(policy: str = DEFAULT_WAIT_POLICY) -> str:
    """Set ``OMP_WAIT_POLICY`` unless the user already did; returns the value in force.

    Warns when torch is already imported and the variable was not set before: OpenMP has then read its settings
    and the call changes nothing for this process (it still reaches child processes through the environment).
    """
    if policy.upper() not in ("PASSIVE", "ACTIVE"):
        raise ValueError(f"OMP_WAIT_POLICY must be PASSIVE or ACTIVE, got {policy!r}")
    was_set = "OMP_WAIT_POLICY" in os.environ
    value = os.environ.setdefault("OMP_WAIT_POLICY", policy.upper())
    if "torch" in sys.modules and not was_set:
        warnings.warn(
            "dial_trl.threads.set_wait_policy() called after torch was imported: OpenMP keeps the wait "
            "policy it read at import",
            stacklevel=2,
        )
    return value


def configure_threads(threads: int = DEFAULT_THREADS) -> int:
    """Use ``threads`` intra-op threads in this process (and one inter-op thread); returns ``threads``."""
    if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
        raise ValueError(f"threads must be an integer >= 1, got {threads!r}")
    import torch

    torch.set_num_threads(threads)
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:  # only settable before the first inter-op parallel work; harmless if already set
        pass
    return threads
