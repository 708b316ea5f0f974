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

The same call keeps freed memory in the process (:func:`keep_freed_memory`). glibc's malloc serves every block
above its mmap threshold (at most 32 MB when it adapts the threshold itself) with a fresh ``mmap`` and unmaps it on
``free``; torch frees and re-allocates its large activations on every forward and backward pass, so each pass
page-faults its memory in again. Measured on a replay forward + backward of 64 scenes x K = 16 (activations of
up to 420 MB; ``reports/perf.md``): 8.2 M page faults and 34 s of system time in a 39 s pass, against 25 k faults
and 15 s with the thresholds raised. It changes where memory comes from, not what is computed; it raises peak
memory (up to half as much again on that replay), and ``DIAL_KEEP_FREED_MEMORY=0`` turns it off.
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
    """Set ``OMP_WAIT_POLICY`` unless the user already did, and keep freed memory (:func:`keep_freed_memory`);
    returns the wait policy in force.

    Warns when torch is already imported and the variable was not set before: OpenMP has then read its settings
    and the call changes nothing for this process (it still reaches child processes through the environment).
    """
    if policy.upper() not in ("PASSIVE", "ACTIVE"):
        raise ValueError(f"OMP_WAIT_POLICY must be PASSIVE or ACTIVE, got {policy!r}")
    keep_freed_memory()
    was_set = "OMP_WAIT_POLICY" in os.environ
    value = os.environ.setdefault("OMP_WAIT_POLICY", policy.upper())
    if "torch" in sys.modules and not was_set:
        warnings.warn(
            "dial_trl.runtime.threads.set_wait_policy() called after torch was imported: OpenMP keeps the wait "
            "policy it read at import",
            stacklevel=2,
        )
    return value


#: glibc ``mallopt`` parameters (malloc.h) and the value both get: blocks up to 1 GiB come from the heap, and up to
#: 1 GiB of free memory at its top is kept rather than returned to the system.
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
KEEP_FREED_BYTES = 1 << 30


def keep_freed_memory(nbytes: int = KEEP_FREED_BYTES) -> bool:
    """Raise glibc's mmap and trim thresholds to ``nbytes`` (see the module doc); returns whether they were set.

    A no-op returning False where the C library has no ``mallopt`` (macOS, musl) or refuses the values, where the
    user chose their own through ``MALLOC_MMAP_THRESHOLD_`` / ``MALLOC_TRIM_THRESHOLD_`` or ``GLIBC_TUNABLES``, and
    with ``DIAL_KEEP_FREED_MEMORY=0``. Takes effect for allocations made after the call, so call it before the
    large ones (recipes call it at start). The price is a higher peak memory: freed blocks stay in the heap, where
    fragmentation keeps some of them from being reused (measured: +8% peak RSS for the GRPO benchmark, +51% for a
    64-scene replay, 10.4 → 15.6 GB).
    """
    if isinstance(nbytes, bool) or not isinstance(nbytes, int) or not 0 < nbytes < 1 << 31:
        raise ValueError(f"nbytes must be an integer in (0, 2**31), got {nbytes!r}")
    if os.environ.get("DIAL_KEEP_FREED_MEMORY", "1") == "0":
        return False
    if any(k in os.environ for k in ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_", "GLIBC_TUNABLES")):
        return False
    import ctypes

    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (AttributeError, OSError):
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    return bool(mallopt(_M_MMAP_THRESHOLD, nbytes)) and bool(mallopt(_M_TRIM_THRESHOLD, nbytes))


def env_threads(default: int = DEFAULT_THREADS) -> int:
    """The user's ``OMP_NUM_THREADS`` when it is a whole number ≥ 1, else ``default``: the recipes' default
    ``--run.threads``."""
    value = os.environ.get("OMP_NUM_THREADS", "").strip()
    return int(value) if value.isdigit() and int(value) >= 1 else default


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
