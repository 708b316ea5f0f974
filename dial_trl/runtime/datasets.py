"""The benchmark a run trains or evaluates on: found, built on first use, checked against a checkpoint's data."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

from dial_trl.data import Benchmark, DatasetError, dataset_dirs, file_manifest, load_benchmark, manifest_files
from dial_trl.runtime.checkpoint import CheckpointError, load_checkpoint


def ensure_benchmark(
    path: str | Path,
    preset: str = "default",
    image_keys: tuple[str, ...] | None = None,
    *,
    expect_hash: str | None = None,
    build_missing: bool = True,
) -> Benchmark:
    """Load the benchmark at ``path``; build it with ``preset`` first when it does not exist and
    ``build_missing`` (a new SFT run's first use of the default data).

    With ``expect_hash`` (a resumed run, or GRPO reading its SFT run's data) the data must be the very data the
    checkpoint was trained on: a different content hash is a :class:`~dial_trl.data.DatasetError`. Nothing is
    ever built then, nor when ``build_missing`` is False: a missing directory is an error that says how to get
    the same data back.
    """
    path = Path(path)
    if not path.exists() and (expect_hash is not None or not build_missing):
        same = (
            f" (a build with the same preset and options has the same content hash {expect_hash})"
            if expect_hash
            else ""
        )
        if not path.is_absolute():  # maybe not gone at all: another working directory
            raise DatasetError(
                f"the dataset {path} this run depends on is not under {Path.cwd()} (a relative path: run from the "
                "directory the run started in, or point --data.dataset (SFT) or --init.dataset (GRPO) at it)"
            )
        raise DatasetError(
            f"the dataset {path} this run depends on is gone. Rebuild the same data there{same}: "
            f"python tools/build_dataset.py --preset {preset} --out {path}; or point --data.dataset (SFT) or "
            "--init.dataset (GRPO) at a copy of it"
        )
    if not path.exists():
        from dial_trl.benchmark.build import PRESETS, build_benchmark

        print(f"[data] {path} not found: building the '{preset}' benchmark there (first use)")
        build_benchmark(path, PRESETS[preset])
    bench = load_benchmark(path, image_keys)
    if damaged := damaged_files(path, bench.meta):
        raise DatasetError(
            f"{path}: {', '.join(damaged[:3])}{' …' if len(damaged) > 3 else ''} differ from what the build wrote "
            "(edited, damaged or missing since; benchmark.json keeps every file's sha256): rebuild the data into a "
            "new directory, or restore the files"
        )
    if bench.meta.get("kind", "highway_env") == "highway_env":  # our simulator builds: their content version too
        from dial_trl.benchmark.build import BENCHMARK_VERSION

        if bench.meta.get("benchmark_version") != BENCHMARK_VERSION:
            raise DatasetError(
                f"{path} was built by benchmark version {bench.meta.get('benchmark_version')}, this code builds "
                f"version {BENCHMARK_VERSION} (other episodes or raters); rebuild it into a new directory"
            )
    found = bench.meta.get("content_hash")
    if expect_hash is not None and found != expect_hash:
        raise DatasetError(
            f"{path} holds other data than this run was trained on (content hash {found}, the "
            f"checkpoint's is {expect_hash}); point --data.dataset (SFT) or --init.dataset (GRPO) at the original data"
        )
    return bench


_MANIFESTS: dict[tuple[str, tuple], dict[str, str]] = {}  # (build, every file's size and mtime) -> sha256 per file


def current_manifest(path: str | Path, meta: dict[str, Any]) -> dict[str, str]:
    """sha256 of every data file of the build at ``path`` as it is now (relative path → digest), computed once per
    process while the files keep their size and modification time."""
    root, dirs = Path(path).resolve(), dataset_dirs(meta)
    listed = manifest_files(root, dirs)
    stamp = tuple((str(f.relative_to(root)), (st := f.stat()).st_size, st.st_mtime_ns) for f in listed)
    key = (str(root), stamp)
    if key not in _MANIFESTS:
        _MANIFESTS[key] = file_manifest(root, dirs)
    return _MANIFESTS[key]


def damaged_files(path: str | Path, meta: dict[str, Any]) -> list[str]:
    """The data files of the build at ``path`` whose sha256 differs from the one its ``benchmark.json`` recorded
    (missing and extra files included); [] for an intact build or one from before the manifest. Each build is
    hashed once per process while its files keep their size and modification time."""
    files = meta.get("files")
    if files is None:
        return []
    found = current_manifest(path, meta)
    return sorted(n for n in {*files, *found} if files.get(n) != found.get(n))


def data_fingerprint(bench: Benchmark) -> str:
    """A short sha256 over every data file's digest as the files are now (:func:`current_manifest`): what an
    evaluation cache keys its entries on, so an entry is never served for data edited since, whether or not the
    build has a manifest that would refuse the edit."""
    manifest = current_manifest(bench.root, bench.meta)
    return hashlib.sha256(json.dumps(manifest, sort_keys=True).encode()).hexdigest()[:16]


def benchmark_key(bench: Benchmark) -> list[Any]:
    """The ``benchmark`` setting of evaluation-cache keys: the build's version, its content hash (what it was built
    from) and :func:`data_fingerprint` (what its files hold now)."""
    return [bench.meta.get("benchmark_version"), bench.meta.get("content_hash"), data_fingerprint(bench)]


def sft_dataset(payload: dict[str, Any]) -> tuple[str, str]:
    """(dataset directory, benchmark preset) an SFT checkpoint was trained on."""
    cfg = payload.get("config", {})
    data = cfg.get("data", cfg)  # grouped configs; a flat (older) one holds the fields at its top level
    return (
        str(payload.get("dataset", data.get("dataset"))),
        str(payload.get("dataset_preset", data.get("dataset_preset", "default"))),
    )


def checkpoint_dataset(payload: dict[str, Any]) -> str:
    """Benchmark directory a recipe checkpoint's policy belongs to: an SFT checkpoint's own; a GRPO checkpoint's
    ``--init.dataset`` when the run set one, else that of the SFT checkpoint it started from (GRPO checkpoints name
    their SFT checkpoint, not a dataset)."""
    if payload.get("kind") != "grpo":
        return sft_dataset(payload)[0]
    init = payload.get("config", {}).get("init", {})
    if init.get("dataset"):
        return str(init["dataset"])
    sft = payload.get("sft_checkpoint")
    if not sft or not Path(sft).is_file():
        raise CheckpointError(
            f"this GRPO checkpoint's SFT checkpoint {sft!r} is not there (a path relative to where the run started), "
            "and the run set no --init.dataset: run from that directory"
        )
    return sft_dataset(load_checkpoint(sft))[0]


def checkpoint_benchmark(payload: dict[str, Any], image_keys: tuple[str, ...] | None = None) -> Benchmark:
    """The benchmark a checkpoint's policy was trained on, verified as a training verifies it: every data file
    against the build's manifest, the build's version, and its content hash against the checkpoint's (an SFT or a
    GRPO checkpoint; :func:`checkpoint_dataset`). Every evaluation reads its data through this."""
    return ensure_benchmark(
        checkpoint_dataset(payload), image_keys=image_keys, build_missing=False, expect_hash=payload.get("dataset_hash")
    )


def grpo_benchmark(
    sft: dict[str, Any],
    sft_path: str | Path,
    image_keys: tuple[str, ...],
    dataset: str = "",
    own_hash: str | None = None,
) -> Benchmark:
    """The benchmark a GRPO run trains on, never rebuilt silently: ``dataset`` when given, else the one its SFT
    checkpoint ``sft`` (loaded from ``sft_path``) trained on, verified by content hash. ``own_hash`` is a resumed
    run's own data hash: a resume continues on its own data, and an SFT checkpoint retrained on other data since is
    refused."""
    if dataset:
        return ensure_benchmark(dataset, image_keys=image_keys, build_missing=False, expect_hash=own_hash)
    name, preset = sft_dataset(sft)
    if own_hash is not None and sft.get("dataset_hash") not in (None, own_hash):
        raise DatasetError(
            f"this run trained on data {own_hash}, but its SFT checkpoint {sft_path} now records data "
            f"{sft['dataset_hash']} (retrained since?): resume from the SFT checkpoint the run started from, or start "
            "a new run"
        )
    return ensure_benchmark(
        name, preset, image_keys, expect_hash=own_hash or sft.get("dataset_hash"), build_missing=False
    )
