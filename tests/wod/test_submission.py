"""WOD-E2E challenge submissions (dial_trl/wod/submission.py): what is written reads back, every field the proto
asks for is set, nothing is replaced unasked or left half-written."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from dial_trl.wod.submission import build_submission, format_num_parameters, validate_submission, write_submission

ROOT = Path(__file__).resolve().parents[2]


def test_submission_round_trip(tmp_path):
    names = ["seqA-000", "seqA-001"]
    traj = torch.randn(2, 20, 2)
    path = write_submission(
        tmp_path / "sub.binproto", names, traj, account_name="me@x", method_name="dial_trl", authors=["A", "B"]
    )
    sub = validate_submission(path.read_bytes(), names)
    assert sub.unique_method_name == "dial_trl" and list(sub.authors) == ["A", "B"]
    assert np.allclose(sub.predictions[1].trajectory.pos_y, traj[1, :, 1].numpy(), atol=1e-6)
    with pytest.raises(ValueError):
        build_submission(names, torch.randn(2, 19, 2), account_name="a", method_name="b")
    with pytest.raises(ValueError):
        build_submission(["x", "x"], traj, account_name="a", method_name="b")


def test_a_submission_never_replaces_a_file_unasked_nor_leaves_a_partial_one(tmp_path, monkeypatch):
    """It overwrote an existing file without asking and left a 0-byte file on a full disk."""
    import errno
    import os

    names, traj = ["seqA-000"], torch.randn(1, 20, 2)
    meta = {"account_name": "me@x", "method_name": "dial_trl"}
    path = tmp_path / "sub.binproto"
    path.write_bytes(b"the user's earlier submission")
    with pytest.raises(FileExistsError, match="overwrite"):
        write_submission(path, names, traj, **meta)
    assert path.read_bytes() == b"the user's earlier submission"
    write_submission(path, names, traj, overwrite=True, **meta)
    validate_submission(path.read_bytes(), names)
    fresh = tmp_path / "new.binproto"

    def full_disk(*_a, **_k):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "replace", full_disk)
    with pytest.raises(OSError):
        write_submission(fresh, names, traj, **meta)
    assert not fresh.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["sub.binproto"]


def test_submission_parameter_count_and_optional_fields():
    assert format_num_parameters(77994) == "78K"
    assert format_num_parameters(1_370_000) == "1370K"
    assert format_num_parameters(3_200_000_000) == "3200M" and format_num_parameters(25_000_000) == "25M"
    assert format_num_parameters(512) == "512"
    traj = torch.zeros(1, 20, 2)
    data = build_submission(
        ["f-000"],
        traj,
        account_name="me@x.org",
        method_name="dial",
        num_model_parameters=77994,
        method_link="https://example.org/dial",
        uses_public_model_pretraining=True,
        public_model_names=["pi0"],
    )
    sub = validate_submission(data, ["f-000"])
    assert (
        sub.num_model_parameters,
        sub.method_link,
        sub.uses_public_model_pretraining,
        list(sub.public_model_names),
    ) == ("78K", "https://example.org/dial", True, ["pi0"])
    with pytest.raises(ValueError, match="multiplier suffix"):
        build_submission(["f-000"], traj, account_name="me@x.org", method_name="dial", num_model_parameters="77,994")
    helptext = subprocess.run(
        [sys.executable, "tools/write_submission.py", "--help"], cwd=ROOT, capture_output=True, text=True
    ).stdout
    for flag in ("--method_link", "--uses_public_model_pretraining", "--public_model_names", "--num_model_parameters"):
        assert flag in helptext
