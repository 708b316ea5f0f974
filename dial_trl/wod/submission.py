"""WOD-E2E challenge submissions: predictions → ``E2EDChallengeSubmission`` binary, validated by parsing it back."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import torch

from dial_trl import keys
from dial_trl.wod.proto import E2ED_SUBMISSION, E2EDChallengeSubmission


def build_submission(frame_names: Sequence[str], trajectories: torch.Tensor, account_name: str,
                     method_name: str, authors: Sequence[str] = (), affiliation: str = "", description: str = "",
                     method_link: str = "", uses_public_model_pretraining: bool = False,
                     num_model_parameters: str = "", public_model_names: Sequence[str] = ()) -> bytes:
    """Serialise one 20-point trajectory (metres, ego frame, 0.25 … 5 s) per frame name."""
    traj = torch.as_tensor(trajectories, dtype=torch.float32)
    if traj.shape != (len(frame_names), keys.FUTURE_STEPS, 2):
        raise ValueError(f"trajectories must be [{len(frame_names)}, 20, 2], got {tuple(traj.shape)}")
    if not torch.isfinite(traj).all():
        raise ValueError("trajectories contain NaN or inf")
    if len(set(frame_names)) != len(frame_names):
        raise ValueError("frame names must be unique")
    sub = E2EDChallengeSubmission(submission_type=E2ED_SUBMISSION, account_name=account_name,
                                  unique_method_name=method_name, affiliation=affiliation, description=description,
                                  method_link=method_link, uses_public_model_pretraining=uses_public_model_pretraining,
                                  num_model_parameters=num_model_parameters)
    sub.authors.extend(authors)
    sub.public_model_names.extend(public_model_names)
    for name, t in zip(frame_names, traj.tolist(), strict=True):
        p = sub.predictions.add(frame_name=name)
        p.trajectory.pos_x.extend(x for x, _ in t)
        p.trajectory.pos_y.extend(y for _, y in t)
    return sub.SerializeToString()


def validate_submission(data: bytes, frame_names: Sequence[str] | None = None) -> E2EDChallengeSubmission:
    """Parse a submission back and check every prediction has exactly 20 points (and the expected names)."""
    sub = E2EDChallengeSubmission.FromString(data)
    if sub.submission_type != E2ED_SUBMISSION:
        raise ValueError(f"submission_type is {sub.submission_type}, expected E2ED_SUBMISSION = 1")
    for p in sub.predictions:
        if len(p.trajectory.pos_x) != keys.FUTURE_STEPS or len(p.trajectory.pos_y) != keys.FUTURE_STEPS:
            raise ValueError(f"{p.frame_name}: {len(p.trajectory.pos_x)} points, expected 20")
    if frame_names is not None and [p.frame_name for p in sub.predictions] != list(frame_names):
        raise ValueError("frame names in the submission differ from the expected ones")
    return sub


def write_submission(path: str | Path, frame_names: Sequence[str], trajectories: torch.Tensor, **meta: object
                     ) -> Path:
    data = build_submission(frame_names, trajectories, **meta)  # type: ignore[arg-type]
    validate_submission(data, frame_names)
    path = Path(path)
    path.write_bytes(data)
    return path
