"""Checkpoints that cannot forget a piece of state, written atomically and loaded with ``weights_only=True``.

A payload is a plain dict of tensors, numbers, strings, lists and dicts (no pickled objects), so
``torch.load(..., weights_only=True)`` reads it. :func:`rng_state` captures every generator a run uses (torch CPU,
Python ``random``, NumPy's legacy global state as plain lists, and any named ``torch.Generator``), so a resumed
run continues exactly where the interrupted one stopped.

Why ``.pt`` and not safetensors for these: a resume needs the optimizer's and schedulers' state dicts and the random
generators, nested structures of numbers, lists and tensors that safetensors (a flat map of tensors) cannot hold; a
finished run's policy is exported in safetensors as well (:mod:`dial_trl.policy.pretrained`).
"""

from __future__ import annotations

import os
import pickle
import random
import re
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch


class CheckpointError(RuntimeError):
    """A checkpoint is missing or unreadable."""


def save_checkpoint(path: str | Path, payload: dict[str, Any]) -> Path:
    """Write ``payload`` to ``path`` atomically and durably (temporary file in the same directory, ``fsync``, then
    ``os.replace``: :func:`dial_trl.files.durable_replace`)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    had_one = path.exists()
    try:
        torch.save(payload, tmp)
        from dial_trl.files import durable_replace

        durable_replace(tmp, path)
    except Exception as err:
        from dial_trl.files import is_disk_full

        if is_disk_full(err):
            then = (
                "the previous checkpoint there is intact. Free space on {} and rerun with --run.resume true"
                if had_one
                else "there was no checkpoint there before (nothing to resume). Free space on {} and start the run "
                "again"
            ).format(path.parent)
            raise CheckpointError(f"disk full while writing {path}; {then}") from err
        raise
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Read a checkpoint written by :func:`save_checkpoint` (weights only: no code in the file is run). Every
    member's CRC is checked first — ``torch.load`` does not, so flipped bytes would load as other numbers — and a
    file that is no checkpoint, or a damaged one, is a one-line :class:`CheckpointError`."""
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"no checkpoint at {path}")
    try:
        with zipfile.ZipFile(path) as archive:
            damaged = archive.testzip()
    except (zipfile.BadZipFile, OSError, EOFError) as err:
        raise CheckpointError(f"{path} is not a checkpoint (not a readable torch zip file: {err})") from None
    except Exception as err:  # zlib errors of a damaged compressed member
        raise CheckpointError(f"{path} is damaged: {' '.join(str(err).split())}") from None
    if damaged is not None:
        raise CheckpointError(
            f"{path} is damaged: its member {damaged} fails its CRC check (a disk or copy error); use another "
            "checkpoint (e.g. best.pt) or retrain"
        )
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as err:  # objects the weights-only reader refuses: never loaded, never advised to
        found = re.search(r"GLOBAL (\S+)", str(err))
        what = f" (here {found.group(1)})" if found else ""
        raise CheckpointError(
            f"{path} holds pickled Python objects{what}, which no checkpoint of this project contains; it is not "
            "loaded, since loading it would run code from the file"
        ) from None
    except Exception as err:  # torch raises several types for truncated or foreign files
        first = " ".join(str(err).split())[:300]
        raise CheckpointError(f"could not read checkpoint {path}: {first}") from err


def rng_state(generators: dict[str, torch.Generator] | None = None) -> dict[str, Any]:
    """Every RNG's state as weights-only-loadable data; ``generators`` are named ``torch.Generator`` s.

    LeRobot's ``lerobot.utils.random_utils.serialize_rng_state`` covers the same global states (Python, NumPy,
    torch, CUDA) as a flat dict for a safetensors file; the recipes also restore named generators (the sampler's
    and the minibatch order's), in the one weights-only checkpoint file, so this keeps its own layout."""
    version, internal, gauss = random.getstate()
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    return {
        "torch": torch.get_rng_state(),
        "python": [version, list(internal), gauss],
        "numpy": [kind, torch.from_numpy(keys.astype(np.int64)), int(pos), int(has_gauss), float(cached)],
        "generators": {k: g.get_state() for k, g in (generators or {}).items()},
    }


def set_rng_state(state: dict[str, Any], generators: dict[str, torch.Generator] | None = None) -> None:
    """Restore what :func:`rng_state` captured."""
    torch.set_rng_state(state["torch"])
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    kind, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((kind, keys.numpy().astype(np.uint32), pos, has_gauss, cached))
    for k, g in (generators or {}).items():
        if k not in state["generators"]:
            raise CheckpointError(f"checkpoint has no state for generator {k!r}")
        g.set_state(state["generators"][k])


def nonfinite_tensors(state: dict[str, Any]) -> list[str]:
    """Names of floating tensors with NaN or inf in a (nested) state dict."""
    bad = []

    def walk(prefix: str, v: Any) -> None:
        if torch.is_tensor(v):
            if v.is_floating_point() and not torch.isfinite(v).all():
                bad.append(prefix)
        elif isinstance(v, dict):
            for k, x in v.items():
                walk(f"{prefix}.{k}" if prefix else str(k), x)
        elif isinstance(v, list | tuple):
            for i, x in enumerate(v):
                walk(f"{prefix}[{i}]", x)

    walk("", state)
    return bad
