"""Write a WOD-E2E challenge submission from a policy checkpoint and a converted test split.

    python tools/write_submission.py --checkpoint runs/grpo/multi-s0/checkpoints/best.pt \
        --dataset datasets/wod_e2e/test --out submission.binproto --account_name me@example.com \
        --method_name dial_trl --authors "A. Author"

Predictions come from the deployment policy (classifier intent → ODE with CFG); frame names are the records'
``context.name`` kept by the converter. The file is parsed back and validated before the path is printed.
"""

from __future__ import annotations

from dial_trl.runtime.cli import interrupt_quietly  # isort: skip

interrupt_quietly("write_submission")  # Ctrl-C while torch loads: one line, status 130 (dial_trl/runtime/cli.py)

import dataclasses
import json
import os
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

from dial_trl.flow_time import NUM_STEPS  # noqa: E402
from dial_trl.policy.guidance import DEPLOYMENT_WEIGHT  # noqa: E402
from dial_trl.runtime.config import option, parse_config  # noqa: E402


@dataclasses.dataclass
class SubmissionConfig:
    """What tools/write_submission.py writes, and the submission's metadata."""

    checkpoint: str = option("", "SFT or GRPO checkpoint to deploy", required=True)
    dataset: str = option("", "converted split (e.g. datasets/wod_e2e/test)", required=True)
    out: str = option("", "submission file written (refused if it exists, unless --overwrite)", required=True)
    account_name: str = option("", "the challenge account name", required=True)
    method_name: str = option("", "the method's name on the leaderboard", required=True)
    authors: tuple[str, ...] = option((), "author names")
    affiliation: str = option("", "the authors' affiliation")
    description: str = option("DIAL: intent-conditioned CFG flow policy + multi-intent GRPO", "method description")
    method_link: str = option("", "URL describing the method (paper, code)")
    uses_public_model_pretraining: bool = option(False, "the model starts from publicly available pretrained weights")
    public_model_names: tuple[str, ...] = option((), "names of those public models")
    num_model_parameters: str = option(
        "", "parameter count as the proto asks (e.g. 200K); default: counted from the checkpoint"
    )
    cfg_weight: float = option(DEPLOYMENT_WEIGHT, "deployment CFG weight (dial_trl.policy.guidance.DEPLOYMENT_WEIGHT)")
    num_steps: int = option(NUM_STEPS, "ODE steps of every decode (DIAL §4.1)", ge=1)
    overwrite: bool = option(False, "replace --out if it exists")


def main(argv: list[str] | None = None) -> None:
    import torch

    from dial_trl.data import SEQUENCES_FILE, load_frames
    from dial_trl.policy.deployment import deploy
    from dial_trl.runtime.policy_io import policy_from_checkpoint
    from dial_trl.wod.submission import write_submission

    args = parse_config(SubmissionConfig, argv, description=__doc__)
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
