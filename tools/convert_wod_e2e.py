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

import argparse
import glob
import os
import sys
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")


def submitit_runner(args: argparse.Namespace, out: Path, split: str):  # noqa: ANN201 - a PartRunner
    """The converter's parts written as submitit jobs of ``--parts-per-job`` parts each (job folders in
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


def main() -> None:
    from dial_trl.wod.convert import ConvertOptions, convert_wod_e2e, write_benchmark_meta
    from dial_trl.wod.tfrecord import TFRecordError

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--input", required=True, help="glob of TFRecord shards (quote it)")
    p.add_argument("--out", required=True, help="output dataset directory, e.g. datasets/wod_e2e/val")
    p.add_argument(
        "--split",
        choices=["train", "val", "test"],
        default=None,
        help="default: from the --out folder name (train / val / test)",
    )
    p.add_argument(
        "--cameras",
        nargs="+",
        default=["FRONT_LEFT", "FRONT", "FRONT_RIGHT"],
        help="WOD-E2E cameras converted (observation.images.<name>)",
    )
    p.add_argument(
        "--image-size", type=int, nargs=2, default=[64, 96], metavar=("H", "W"), help="camera images resized to H x W"
    )
    p.add_argument(
        "--sequences-per-part",
        type=int,
        default=50,
        help="sequences per part file (a killed conversion resumes at part granularity)",
    )
    p.add_argument("--no-verify-crc", action="store_true", help="skip CRC checks (faster, unsafe)")
    p.add_argument(
        "--launcher",
        choices=["local", "submitit"],
        default="local",
        help="where the parts are written: in this process, or as submitit jobs of --parts-per-job parts each "
        "(the [cluster] extra; the inputs and the output's folder on a path the nodes share). The index and the "
        "merge run here either way",
    )
    p.add_argument("--cluster", choices=["slurm", "local", "debug"], default="slurm", help="submitit's executor")
    p.add_argument("--parts-per-job", type=int, default=20, help="parts written by each job (submitit)")
    p.add_argument("--partition", default="", help="SLURM partition (submitit; empty: the cluster's default)")
    p.add_argument("--account", default="", help="SLURM account (submitit; empty: the user's default)")
    p.add_argument("--cpus-per-job", type=int, default=4, help="CPUs per job (submitit)")
    p.add_argument("--mem-gb", type=float, default=16.0, help="memory per job, GiB (submitit)")
    p.add_argument("--timeout-min", type=int, default=240, help="time limit per job, minutes (submitit)")
    p.add_argument("--array-parallelism", type=int, default=64, help="jobs in flight at once (submitit)")
    args = p.parse_args()
    if args.parts_per_job < 1:
        p.error("--parts-per-job must be at least 1")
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
        verify_crc=not args.no_verify_crc,
    )
    runner = submitit_runner(args, out, split) if args.launcher == "submitit" else None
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
