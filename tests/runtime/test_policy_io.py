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


def test_a_frozen_backbones_checkpoint_loads_after_its_weights_file_is_gone(tmp_path):
    """GRPO from a frozen torchvision-backbone SFT checkpoint refused once the original weights file was moved,
    although the checkpoint's state dict holds those weights (docs/backbones.md): it rebuilds from the state dict."""
    import warnings

    import torch
    import torchvision

    from dial_trl import keys
    from dial_trl.policy.normalizer import Normalizer
    from dial_trl.runtime.checkpoint import save_checkpoint
    from dial_trl.runtime.policy_io import make_policy, policy_from_checkpoint

    weights = tmp_path / "resnet18.pth"
    torch.manual_seed(0)
    torch.save(torchvision.models.resnet18().state_dict(), weights)
    spec = {"backend": "torchvision:resnet18", "weights": str(weights), "mode": "frozen", "grid": 2}
    config = {"dim": 32, "encoder_depth": 1, "head_depth": 1, "heads": 2, "image_keys": [keys.BEV]}
    config["image_encoder"] = spec
    policy = make_policy(config, Normalizer.identity())
    save_checkpoint(tmp_path / "sft.pt", {"kind": "sft", "model": policy.state_dict(), "model_config": config})
    weights.unlink()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no "random backbone" warning: the weights come from the checkpoint
        again, _ = policy_from_checkpoint(tmp_path / "sft.pt")
    assert all(
        torch.equal(a, b) for a, b in zip(policy.state_dict().values(), again.state_dict().values(), strict=True)
    )
