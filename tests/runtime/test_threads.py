"""The CPU thread policy (dial_trl/runtime/threads.py): 2 intra-op threads, passive OpenMP waiting set before
torch loads.

The speed behind the choice is measured by tools/bench_threads.py (reports/perf.md); these tests check the policy
itself, not timings.
"""

import os
import subprocess
import sys
from pathlib import Path

import pytest

from dial_trl.runtime import threads

ROOT = Path(__file__).resolve().parents[2]


def test_defaults_are_the_documented_policy():
    assert threads.DEFAULT_THREADS == 2
    assert threads.DEFAULT_WAIT_POLICY == "PASSIVE"


@pytest.mark.parametrize("recipe,cls", [("sft", "SFTConfig"), ("grpo_multi_intent", "GRPOConfig")])
def test_recipes_default_to_the_policy_and_set_it_before_torch(recipe, cls):
    # A clean interpreter without OMP_WAIT_POLICY: loading the recipe must set PASSIVE before torch is imported
    # (set_wait_policy warns otherwise; the warning is turned into an error here).
    code = f"""
import importlib, os, warnings
warnings.filterwarnings("error", message=".*set_wait_policy.*")
mod = importlib.import_module("recipes.{recipe}")
threads = mod.{cls}().run.threads
print(os.environ["OMP_WAIT_POLICY"], threads)
"""
    # without OMP_NUM_THREADS either, so that --run.threads takes its default (not the caller's setting)
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_WAIT_POLICY", "OMP_NUM_THREADS")}
    out = subprocess.run([sys.executable, "-c", code], env=env, cwd=ROOT, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split() == ["PASSIVE", str(threads.DEFAULT_THREADS)]


def test_a_user_setting_wins(monkeypatch):
    monkeypatch.setenv("OMP_WAIT_POLICY", "ACTIVE")
    assert threads.set_wait_policy() == "ACTIVE"
    assert os.environ["OMP_WAIT_POLICY"] == "ACTIVE"


def test_late_call_warns(monkeypatch):
    monkeypatch.delenv("OMP_WAIT_POLICY", raising=False)
    import torch  # noqa: F401  (already loaded in this process: the policy can no longer take effect here)

    with pytest.warns(UserWarning, match="after torch was imported"):
        assert threads.set_wait_policy() == "PASSIVE"


def test_bad_values_are_refused():
    with pytest.raises(ValueError, match="PASSIVE or ACTIVE"):
        threads.set_wait_policy("lazy")
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="integer >= 1"):
            threads.configure_threads(bad)


def test_configure_threads_sets_torch():
    import torch

    before = torch.get_num_threads()
    try:
        assert threads.configure_threads(1) == 1
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)


# Allocates a 64 MiB block with malloc, with or without keep_freed_memory() first, and prints how many bytes the
# block added to glibc's mmapped regions (mallinfo2().hblkhd) and how many are free in its heap once it is freed.
MALLOC_PROBE = """
import ctypes, sys
from dial_trl.runtime import threads
kept = threads.keep_freed_memory() if sys.argv[1] == "keep" else None
libc = ctypes.CDLL(None)
class Info(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in
                "arena ordblks smblks hblks hblkhd usmblks fsmblks uordblks fordblks keepcost".split()]
libc.mallinfo2.restype = Info
libc.malloc.restype, libc.malloc.argtypes = ctypes.c_void_p, (ctypes.c_size_t,)
libc.free.argtypes = (ctypes.c_void_p,)
before = libc.mallinfo2().hblkhd
block = libc.malloc(64 << 20)
mapped = libc.mallinfo2().hblkhd - before
libc.free(block)
print(kept, mapped, libc.mallinfo2().fordblks)
"""


@pytest.mark.skipif(sys.platform != "linux" or os.confstr("CS_GNU_LIBC_VERSION") is None, reason="glibc only")
def test_keep_freed_memory_serves_large_blocks_from_the_heap_and_keeps_them():
    def probe(mode: str, **extra: str) -> list[str]:
        env = {k: v for k, v in os.environ.items() if not k.startswith(("MALLOC_", "GLIBC_TUNABLES", "DIAL_KEEP"))}
        env.update(extra)
        done = subprocess.run(
            [sys.executable, "-c", MALLOC_PROBE, mode], capture_output=True, text=True, env=env, check=True
        )
        return done.stdout.split()

    kept, mapped, free_after = probe("keep")
    assert kept == "True" and int(mapped) == 0 and int(free_after) >= 64 << 20  # heap block, kept when freed
    kept, mapped, free_after = probe("default")
    assert kept == "None" and int(mapped) >= 64 << 20 and int(free_after) < 64 << 20  # its own mmap, unmapped
    kept, mapped, free_after = probe("keep", DIAL_KEEP_FREED_MEMORY="0")  # switched off: glibc's own behaviour
    assert kept == "False" and int(mapped) >= 64 << 20


def test_keep_freed_memory_leaves_a_users_malloc_settings_alone(monkeypatch):
    monkeypatch.setenv("DIAL_KEEP_FREED_MEMORY", "0")
    assert threads.keep_freed_memory() is False
    monkeypatch.delenv("DIAL_KEEP_FREED_MEMORY")
    monkeypatch.setenv("MALLOC_MMAP_THRESHOLD_", "65536")
    assert threads.keep_freed_memory() is False
    with pytest.raises(ValueError, match="nbytes must be an integer"):
        threads.keep_freed_memory(1 << 31)


def test_omp_num_threads_is_the_default_when_run_threads_is_not_given():
    """A user's OMP_NUM_THREADS is honoured (a run once recorded 2 threads under OMP_NUM_THREADS=1); --run.threads
    still wins, and without either the default is 2."""
    code = (
        "import sys\n"
        "from dial_trl.runtime.config import parse_config\n"
        "from recipes.sft import SFTConfig, PRESETS_DIR\n"
        "print(parse_config(SFTConfig, sys.argv[1:], presets_dir=PRESETS_DIR).run.threads)\n"
    )
    import os

    def threads(env_value, *argv):
        env = {k: v for k, v in os.environ.items() if k != "OMP_NUM_THREADS"}
        if env_value is not None:
            env["OMP_NUM_THREADS"] = env_value
        out = subprocess.run([sys.executable, "-c", code, *argv], env=env, cwd=ROOT, capture_output=True, text=True)
        assert out.returncode == 0, out.stderr[-2000:]
        return int(out.stdout.strip().splitlines()[-1])

    assert threads(None) == 2
    assert threads("1") == 1
    assert threads("1", "--run.threads", "3") == 3
    assert threads("not-a-number") == 2
