"""Convert WOD-E2E TFRecords (no TensorFlow needed) into LeRobot datasets with the benchmark's schema.

    python tools/convert_wod_e2e.py --input 'DIR/training.tfrecord*' --out datasets/wod_e2e/train --split train
    python tools/convert_wod_e2e.py --input 'DIR/val.tfrecord*' --out datasets/wod_e2e/val --split val
    python tools/convert_wod_e2e.py --input 'DIR/test.tfrecord*' --out datasets/wod_e2e/test --split test

When both train and val exist under one root, that root becomes loadable by the recipes
(`python recipes/sft.py --data.dataset datasets/wod_e2e --data.image_keys observation.images.front ...`).
Rerunning after
an interruption continues from the saved index and the finished parts.
"""

from __future__ import annotations

from dial_trl.runtime.cli import interrupt_quietly  # isort: skip

interrupt_quietly("convert_wod_e2e")  # Ctrl-C while torch loads: one line, status 130 (dial_trl/runtime/cli.py)

import dataclasses
import glob
import os
import sys
from pathlib import Path

from dial_trl.reproduce.launchers import CLUSTERS
from dial_trl.runtime.config import group, option, parse_config

os.environ.setdefault("HF_HUB_OFFLINE", "1")


def submitit_runner(args: ConvertLauncherConfig, out: Path, split: str):  # noqa: ANN201 - a PartRunner
    """The converter's parts written as submitit jobs of ``--launcher.parts_per_job`` parts each (job folders in
    ``<out>.parts/jobs/``)."""
    from dial_trl.reproduce.launchers import SubmititLauncher
    from dial_trl.wod.convert import JOBS_DIR, write_parts

    launcher = SubmititLauncher(
        out.with_name(out.name + ".parts") / JOBS_DIR,
        cluster=args.cluster,
        partition=args.partition,
        account=args.account,
        cpus_per_job=args.cpus_per_job,
        mem_gb=args.mem_gb,
        timeout_min=args.timeout_min,
        array_parallelism=args.array_parallelism,
    )

    def runner(tasks: list) -> list:
        groups = [tasks[i : i + args.parts_per_job] for i in range(0, len(tasks), args.parts_per_job)]
        return launcher.map_groups(write_parts, groups, name=f"convert-{split}", desc=f"convert {split} (jobs)")

    return runner


@dataclasses.dataclass
class ConvertLauncherConfig:
    """Where the parts are written: in this process, or as submitit jobs (the names of recipes/report.py's
    --launcher group). '--launcher submitit' is short for '--launcher.kind submitit'."""

    kind: str = option(
        "local",
        "'local': in this process; 'submitit': jobs of --launcher.parts_per_job parts each (the [cluster] extra; the "
        "inputs and the output's folder on a path the nodes share). The index and the merge run here either way",
        choices=("local", "submitit"),
    )
    cluster: str = option("slurm", "submitit's executor", choices=CLUSTERS)
    parts_per_job: int = option(20, "parts written by each job", ge=1)
    partition: str = option("", "SLURM partition (empty: the cluster's default)")
    account: str = option("", "SLURM account (empty: the user's default)")
    cpus_per_job: int = option(4, "CPUs per job", ge=1)
    mem_gb: float = option(16.0, "memory per job, GiB", gt=0)
    timeout_min: int = option(240, "time limit per job, minutes", ge=1)
    array_parallelism: int = option(64, "jobs in flight at once", ge=1)


@dataclasses.dataclass
class ConvertConfig:
    """What tools/convert_wod_e2e.py converts, and where it runs."""

    input: str = option("", "glob of TFRecord shards (quote it)", required=True)
    out: str = option("", "output dataset directory, e.g. datasets/wod_e2e/val", required=True)
    split: str | None = option(
        None, "default: from the --out folder name (train / val / test)", choices=(None, "train", "val", "test")
    )
    cameras: tuple[str, ...] = option(
        ("FRONT_LEFT", "FRONT", "FRONT_RIGHT"), "WOD-E2E cameras converted (observation.images.<name>)"
    )
    image_size: tuple[int, int] = option((64, 96), "camera images resized to H W", ge=8)
    sequences_per_part: int = option(
        50, "sequences per part file (a killed conversion resumes at part granularity)", ge=1
    )
    verify_crc: bool = option(True, "check every record's CRCs (false: faster, unsafe)")
    launcher: ConvertLauncherConfig = group(ConvertLauncherConfig, "where the parts are written")


def main(argv: list[str] | None = None) -> None:
    from dial_trl.wod.convert import ConvertOptions, convert_wod_e2e, write_benchmark_meta
    from dial_trl.wod.tfrecord import TFRecordError

    args = parse_config(ConvertConfig, argv, description=__doc__)
    inputs = sorted(glob.glob(args.input))
    if not inputs:
        sys.exit(f"error: no file matches {args.input!r}")
    out = Path(args.out)
    split = args.split or out.name
    if split not in ("train", "val", "test"):
        sys.exit("error: pass --split (train, val or test)")
    opts = ConvertOptions(
        split=split,
        cameras=tuple(args.cameras),
        image_size=tuple(args.image_size),
        sequences_per_part=args.sequences_per_part,
        verify_crc=args.verify_crc,
    )
    runner = submitit_runner(args.launcher, out, split) if args.launcher.kind == "submitit" else None
    try:
        stats = convert_wod_e2e(inputs, out, opts, part_runner=runner)
    except (TFRecordError, FileExistsError, ValueError) as err:
        sys.exit(f"error: {err}")
    print(
        f"converted {stats.records} records of {stats.sequences} sequences → {stats.frames_written} frames at "
        f"{out} (dropped {stats.frames_without_raters} frames without rated raters, "
        f"{stats.unrated_rater_trajectories} unrated rater trajectories)"
    )
    if (out.parent / "train" / "meta").exists() and (out.parent / "val" / "meta").exists():
        print(f"benchmark root ready for the recipes: {write_benchmark_meta(out.parent)}")


if __name__ == "__main__":
    from dial_trl.runtime.cli import run_cli

    run_cli(main, "convert_wod_e2e")
