"""dial_trl.policy.pretrained: a policy written as LeRobot writes its policies (config.json + model.safetensors)
and read back equal, with no code run; the recipes' export beside their checkpoints."""

import json

import pytest
import torch

from dial_trl import keys
from dial_trl.policy.pretrained import FlowPolicyConfig, from_pretrained, save_pretrained
from dial_trl.runtime.policy_io import make_policy

MODEL = {"dim": 32, "encoder_depth": 1, "head_depth": 1, "heads": 2, "image_keys": [keys.BEV]}


def test_a_saved_policy_loads_back_with_every_weight_and_statistic(tmp_path):
    from dial_trl.policy.normalizer import Normalizer

    torch.manual_seed(0)
    norm = Normalizer.fit(torch.randn(50, 20, 2) * 5, torch.randn(50, 16, 6), torch.rand(50, 1) * 10)
    policy = make_policy(MODEL, norm)
    config = FlowPolicyConfig.from_model_config(MODEL)
    save_pretrained(policy, tmp_path / "pm", config)
    back, read = from_pretrained(tmp_path / "pm")
    a, b = policy.state_dict(), back.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)  # the normaliser's statistics too
    assert read == config and not back.training
    on_disk = json.loads((tmp_path / "pm" / "config.json").read_text())
    assert on_disk["type"] == "dial_flow" and on_disk["chunk_size"] == on_disk["n_action_steps"] == 20
    assert on_disk["output_features"] == {"action": {"type": "ACTION", "shape": [20, 2]}}
    assert on_disk["input_features"][keys.BEV]["type"] == "VISUAL" and keys.INTENT in on_disk["input_features"]
    from safetensors.torch import load_file

    stored = set(load_file(tmp_path / "pm" / "model.safetensors"))  # tensors only: nothing to unpickle
    # each tensor once: the normaliser the encoder shares with the policy is stored under one of its two names
    assert stored <= set(a) and any(k.endswith("normalizer.action_std") for k in stored)


def test_an_ordinary_sft_config_has_no_intent_input():
    config = FlowPolicyConfig.from_model_config(MODEL, unconditional=True)
    assert keys.INTENT not in config.input_features and config.unconditional


def test_a_directory_of_another_policy_or_architecture_is_one_line(tmp_path):
    save_pretrained(make_policy(MODEL, _identity()), tmp_path / "pm", FlowPolicyConfig.from_model_config(MODEL))
    with pytest.raises(ValueError, match="no pretrained policy directory"):
        from_pretrained(tmp_path / "nothing")
    config = json.loads((tmp_path / "pm" / "config.json").read_text())
    (tmp_path / "pm" / "config.json").write_text(json.dumps({**config, "dim": 48}))
    with pytest.raises(ValueError, match="not the weights of this config's policy"):
        from_pretrained(tmp_path / "pm")
    (tmp_path / "pm" / "config.json").write_text(json.dumps({**config, "type": "act"}))
    with pytest.raises(ValueError, match="a 'dial_flow' policy config, not 'act'"):
        from_pretrained(tmp_path / "pm")


def _identity():
    from dial_trl.policy.normalizer import Normalizer

    return Normalizer.identity()
