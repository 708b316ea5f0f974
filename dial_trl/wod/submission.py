"""WOD-E2E challenge submissions: predictions → ``E2EDChallengeSubmission`` binary, validated by parsing it back."""

from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path

import torch

from dial_trl import keys
from dial_trl.files import atomic_write_bytes
from dial_trl.wod.proto import E2ED_SUBMISSION, E2EDChallengeSubmission

_PARAMS = re.compile(r"^[1-9][0-9]*[KMB]?$|^0$")


def format_num_parameters(n: int) -> str:
    """A parameter count as the submission proto asks for it: an integer with a multiplier suffix ("78K",
    "1370K", "7B"). The largest of B / M / K that leaves at least two significant digits is used, so the
    rounding error stays under 5%; counts under 10,000 are written plainly."""
    if isinstance(n, bool) or not isinstance(n, int) or n < 0:
        raise ValueError(f"a parameter count must be a non-negative integer, got {n!r}")
    for suffix, m in (("B", 10**9), ("M", 10**6), ("K", 10**3)):
        if n / m >= 10:
            return f"{round(n / m)}{suffix}"
    return str(n)


def build_submission(
    frame_names: Sequence[str],
    trajectories: torch.Tensor,
    *,
    account_name: str,
    method_name: str,
    authors: Sequence[str] = (),
    affiliation: str = "",
    description: str = "",
    method_link: str = "",
    uses_public_model_pretraining: bool = False,
    num_model_parameters: str | int = "",
    public_model_names: Sequence[str] = (),
) -> bytes:
    """Serialise one 20-point trajectory (metres, ego frame, 0.25 … 5 s) per frame name.

    ``num_model_parameters`` is an int (formatted by :func:`format_num_parameters`) or a string already in the
    proto's form (digits with an optional K / M / B suffix). ``account_name`` and ``method_name`` are required.
    """
    if not account_name or not method_name:
        raise ValueError("account_name and method_name are required by the submission format")
    if isinstance(num_model_parameters, int):
        num_model_parameters = format_num_parameters(num_model_parameters)
    if num_model_parameters and not _PARAMS.match(num_model_parameters):
        raise ValueError(
            f"num_model_parameters {num_model_parameters!r} must be an integer with an optional "
            "multiplier suffix K, M or B (e.g. '200K')"
        )
    traj = torch.as_tensor(trajectories, dtype=torch.float32)
    if traj.shape != (len(frame_names), keys.FUTURE_STEPS, 2):
        raise ValueError(f"trajectories must be [{len(frame_names)}, 20, 2], got {tuple(traj.shape)}")
    if not torch.isfinite(traj).all():
        raise ValueError("trajectories contain NaN or inf")
    if len(set(frame_names)) != len(frame_names):
        raise ValueError("frame names must be unique")
    sub = E2EDChallengeSubmission(
        submission_type=E2ED_SUBMISSION,
        account_name=account_name,
        unique_method_name=method_name,
        affiliation=affiliation,
        description=description,
        method_link=method_link,
        uses_public_model_pretraining=uses_public_model_pretraining,
        num_model_parameters=num_model_parameters,
    )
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


def write_submission(
    path: str | Path,
    frame_names: Sequence[str],
    trajectories: torch.Tensor,
    *,
    overwrite: bool = False,
    **meta: object,
) -> Path:
    """Build, validate and write a submission to ``path`` atomically (the old file or the new one, never a part).
    An existing file is replaced only with ``overwrite``: :class:`FileExistsError` otherwise."""
    path = Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} exists; pass --overwrite (overwrite=True) to replace it")
    if path.is_dir():
        raise IsADirectoryError(f"{path} is a directory; give a file name, e.g. {path / 'submission.binproto'}")
    data = build_submission(frame_names, trajectories, **meta)  # type: ignore[arg-type]
    validate_submission(data, frame_names)
    return atomic_write_bytes(path, data)
