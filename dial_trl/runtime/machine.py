"""The machine a run segment ran on, recorded in ``machines.jsonl`` beside its checkpoints.

Runs are bit-exact on one machine but not across CPUs, so a report says where each number was computed."""

from __future__ import annotations

import json
import os
import subprocess
import time
from pathlib import Path
from typing import Any

import torch

MACHINES = "machines.jsonl"


def machine_info() -> dict[str, Any]:
    """What a result depends on besides code, data and seeds.

    Runs are bit-exact on one machine but not across CPUs: the instruction set torch dispatches its kernels to
    (``torch.backends.cpu.get_cpu_capability()``) changes float rounding, and training amplifies it (README,
    "Reproducibility"). So every run directory records the machine of each of its segments.
    """
    cpu = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "cpu": cpu,
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "threads": torch.get_num_threads(),
        "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", "unset"),
        "torch": torch.__version__,
        "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
    }


def describe_machine(info: dict[str, Any]) -> str:
    gpu = f", {info['cuda']}" if info.get("cuda") else ""
    return f"{info['cpu']} ({info['cpu_capability']}, {info['threads']} threads{gpu}), torch {info['torch']}"


def record_machine(run_dir: Path, resume: bool) -> None:
    """Append this segment's :func:`machine_info` and the code it ran (:func:`code_version` of the checkout
    ``dial_trl`` was imported from) to ``machines.jsonl`` (one line per start or resume), so a report can say
    where and with what its numbers were computed."""
    code = code_version(Path(__file__).resolve().parents[2])
    stamp = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    with open(run_dir / MACHINES, "a") as f:
        f.write(json.dumps({"time": stamp, "resume": resume, **machine_info(), "code": code}) + "\n")


def code_version(root: str | Path = ".") -> str:
    """The git commit of the code (``+dirty`` with uncommitted changes outside the outputs: reports/ and the figures
    in docs/, which the main job renders); ``unknown`` outside git."""
    try:
        head = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True, text=True, check=True
        )
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no", "--", ".", ":!reports", ":!docs/*.png"],
            cwd=root,
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()  # reports and rendered figures are outputs
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return head.stdout.strip() + ("+dirty" if dirty else "")
