"""Write a WOD-E2E challenge submission from a policy checkpoint and a converted test split.

    python tools/write_submission.py --checkpoint runs/grpo/multi-s0/checkpoints/best.pt \
        --dataset datasets/wod_e2e/test --out submission.binproto --account-name me@example.com \
        --method-name dial_trl --authors "A. Author"

Predictions come from the deployment policy (classifier intent → ODE with CFG); frame names are the records'
``context.name`` kept by the converter. The file is parsed back and validated before the path is printed.
"""

from __future__ import annotations

from dial_trl.runtime.cli import interrupt_quietly  # isort: skip

interrupt_quietly("write_submission")  # Ctrl-C while torch loads: one line, status 130 (dial_trl/runtime/cli.py)

import argparse
import json
import os
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")


def main() -> None:
    import torch

    from dial_trl.data import SEQUENCES_FILE, load_frames
    from dial_trl.flow_time import NUM_STEPS  # the default of --num-steps (DIAL §4.1)
    from dial_trl.policy.deployment import deploy
    from dial_trl.policy.guidance import DEPLOYMENT_WEIGHT
    from dial_trl.runtime.policy_io import policy_from_checkpoint
    from dial_trl.wod.submission import write_submission

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True, help="SFT or GRPO checkpoint to deploy")
    p.add_argument("--dataset", required=True, help="converted split (e.g. datasets/wod_e2e/test)")
    p.add_argument("--out", required=True, help="submission file written (refused if it exists, unless --overwrite)")
    p.add_argument("--account-name", required=True, help="the challenge account name")
    p.add_argument("--method-name", required=True, help="the method's name on the leaderboard")
    p.add_argument("--authors", nargs="*", default=[], help="author names")
    p.add_argument("--affiliation", default="", help="the authors' affiliation")
    p.add_argument(
        "--description",
        default="DIAL: intent-conditioned CFG flow policy + multi-intent GRPO",
        help="method description",
    )
    p.add_argument("--method-link", default="", help="URL describing the method (paper, code)")
    p.add_argument(
        "--uses-public-model-pretraining",
        action="store_true",
        help="the model starts from publicly available pretrained weights",
    )
    p.add_argument("--public-model-names", nargs="*", default=[], help="names of those public models")
    p.add_argument(
        "--num-model-parameters",
        default="",
        help="parameter count as the proto asks (e.g. 200K); default: counted from the checkpoint",
    )
    p.add_argument("--cfg-weight", type=float, default=DEPLOYMENT_WEIGHT, help="deployment CFG weight")
    p.add_argument("--num-steps", type=int, default=NUM_STEPS, help="ODE steps of every decode (DIAL §4.1)")
    p.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    args = p.parse_args()
    out = Path(args.out)
    if out.is_dir():
        raise SystemExit(f"--out {out} is a directory; give a file name, e.g. {out / 'submission.binproto'}")
    if out.exists() and not args.overwrite:
        raise SystemExit(f"--out {out} exists; pass --overwrite to replace it")
    if not out.parent.is_dir():
        raise SystemExit(f"--out {out}: the directory {out.parent} does not exist")
    policy, _ = policy_from_checkpoint(args.checkpoint)
    table = load_frames(args.dataset, tuple(policy.image_keys))
    seqs = json.loads((Path(args.dataset) / "meta" / SEQUENCES_FILE).read_text())
    names = [n for s in sorted(seqs, key=lambda r: r["episode_index"]) for n in s["frame_names"]]
    if len(names) != table.frames.batch_size[0]:
        raise SystemExit(f"{len(names)} frame names for {table.frames.batch_size[0]} frames: re-convert the split")
    with torch.no_grad():
        traj = deploy(policy, table.frames, cfg_weight=args.cfg_weight, num_steps=args.num_steps).trajectory
    n_params = args.num_model_parameters or sum(q.numel() for q in policy.parameters())
    path = write_submission(
        args.out,
        names,
        traj,
        account_name=args.account_name,
        method_name=args.method_name,
        authors=args.authors,
        affiliation=args.affiliation,
        description=args.description,
        method_link=args.method_link,
        uses_public_model_pretraining=args.uses_public_model_pretraining,
        public_model_names=args.public_model_names,
        num_model_parameters=n_params,
        overwrite=args.overwrite,
    )
    print(f"wrote and validated {path} ({len(names)} frames)")


if __name__ == "__main__":
    from dial_trl.runtime.cli import run_cli

    run_cli(main, "write_submission")
