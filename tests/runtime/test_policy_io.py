"""Fault injection and bad input for loading a policy from a checkpoint."""

import pytest

from dial_trl import keys
from dial_trl.runtime.checkpoint import CheckpointError, save_checkpoint
from dial_trl.runtime.policy_io import make_policy, policy_from_checkpoint


def test_model_config_mismatch_is_one_line(tmp_path):
    from dial_trl.policy.normalizer import Normalizer

    cfg = {"dim": 32, "encoder_depth": 1, "head_depth": 1, "heads": 2, "image_keys": [keys.BEV]}
    policy = make_policy(cfg, Normalizer.identity())
    save_checkpoint(tmp_path / "c.pt", {"model": policy.state_dict(), "model_config": {**cfg, "dim": 64}})
    with pytest.raises(CheckpointError, match="another architecture"):
        policy_from_checkpoint(tmp_path / "c.pt")
