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
    args = p.parse_args()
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
    try:
        stats = convert_wod_e2e(inputs, out, opts)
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
