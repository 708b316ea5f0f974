"""LeRobot's SmolVLA as DIAL's flow policy (dial_trl/policy/vla.py): a tiny random SmolVLM written locally, offline.

Each check is against an independent value: the velocity against LeRobot's own SmolVLA decode step, the stored
path log-prob against its replay, the loaded weights against the file they came from, frozen weights against a copy
taken before the step, the prefix length counted by hand from the tiny config."""

import json
import math
import socket

import pytest
import torch
from tensordict import TensorDict

pytest.importorskip("transformers")
pytest.importorskip("num2words")

from dial_trl import keys  # noqa: E402
from dial_trl.intents import NULL_INTENT  # noqa: E402
from dial_trl.objectives.flow_matching import FlowMatchingLoss  # noqa: E402
from dial_trl.policy.actor import IntentFlowActor, check_replay  # noqa: E402
from dial_trl.policy.normalizer import Normalizer  # noqa: E402
from dial_trl.policy.vla import (  # noqa: E402
    STATE_INPUT,
    SmolVLAFlowPolicy,
    ensure_tiny_smolvlm,
    make_vla_policy,
)


@pytest.fixture(scope="session")
def tiny_vlm(tmp_path_factory):
    return ensure_tiny_smolvlm(tmp_path_factory.mktemp("vlm") / "tiny_smolvlm")


def normalizer():
    g = torch.Generator().manual_seed(3)
    return Normalizer(
        action_mean=torch.randn(20, 2, generator=g),
        action_std=torch.rand(20, 2, generator=g) + 0.5,
        state_mean=torch.zeros(16, 6),
        state_std=torch.ones(16, 6),
        speed_mean=torch.tensor([10.0]),
        speed_std=torch.tensor([5.0]),
    )


def make(tiny_vlm, seed=0, **kwargs):
    torch.manual_seed(seed)
    return SmolVLAFlowPolicy(normalizer(), vlm=tiny_vlm, **kwargs)


def frames(batch, seed=0):
    g = torch.Generator().manual_seed(seed)
    return TensorDict(
        {
            keys.STATE: torch.randn(*batch, 16, 6, generator=g),
            keys.INIT_SPEED: torch.rand(*batch, 1, generator=g) * 20,
            keys.ROUTE: torch.randint(0, 4, (*batch, 1), generator=g),
            keys.BEV: torch.randint(0, 256, (*batch, 3, 48, 64), generator=g, dtype=torch.uint8),
            keys.INTENT: torch.randint(0, 8, (*batch, 1), generator=g),
            keys.ACTION: torch.randn(*batch, 20, 2, generator=g) * 5,
        },
        batch_size=batch,
    )


def obs_of(policy, td):
    return {k: td.get(k) for k in policy.observation_keys}


def test_shapes_and_the_prefix_length_counted_from_the_tiny_config(tiny_vlm):
    policy = make(tiny_vlm)
    td = frames((3,))
    prefix = policy.encode(obs_of(policy, td))
    # 32 x 32 image, 8 x 8 patches → 16 patches, pixel shuffle 2 → 4 image tokens; the longest prompt has two words
    # ("go straight", "turn left", ...); one state token
    assert prefix.shape == (3, 4 + 2 + 1, policy.layout.features)
    lay = policy.layout
    assert (lay.hidden, lay.layers, lay.kv_heads, lay.head_dim) == (64, 2, 2, 16)
    assert lay.features == 64 + 2 * 2 * (2 * 16) + 1
    assert policy.velocity(prefix, torch.randn(3, 20, 2), torch.rand(3), td[keys.INTENT]).shape == (3, 20, 2)
    assert policy.intent_logits(prefix).shape == (3, 8)
    assert policy.model.state_proj.in_features == STATE_INPUT == 16 * 6 + 1


def test_velocity_is_smolvlas_own_decode_step_plus_the_intent(tiny_vlm, monkeypatch):
    """With the intent embedding at zero, the velocity is LeRobot's SmolVLA denoise step (its own prefix embedding,
    KV cache and expert) on the zero-padded action; the intent then only adds to the suffix."""
    from lerobot.policies.common.vla_utils import make_att_2d_masks
    from transformers.cache_utils import DynamicLayer

    # LeRobot 0.6's denoise step trims its cache after computing the velocity with a call today's transformers
    # refuses; the velocity is computed before it, and this test's cache is used once
    monkeypatch.setattr(DynamicLayer, "crop", lambda self, tokens: None)

    policy = make(tiny_vlm).eval()
    td = frames((3,), seed=1)
    obs = obs_of(policy, td)
    x, t = torch.randn(3, 20, 2), torch.tensor([1.0, 0.6, 0.1])
    with torch.no_grad():
        policy.intent.weight.zero_()
        model = policy.model
        speed = (obs[keys.INIT_SPEED] - 10.0) / 5.0  # the test normaliser's speed statistics; its state's are 0, 1
        state = torch.cat([obs[keys.STATE].flatten(1), speed], -1)
        route = obs[keys.ROUTE].reshape(-1)
        images = [policy._images(obs)[0]]
        embs, pad, att = model.embed_prefix(
            images, [torch.ones(3, dtype=torch.bool)], policy.prompt_tokens[route], policy.prompt_masks[route], state
        )
        _, cache = model.vlm_with_expert.forward(
            attention_mask=make_att_2d_masks(pad, att),
            position_ids=torch.cumsum(pad, 1) - 1,
            past_key_values=None,
            inputs_embeds=[embs, None],
            use_cache=True,
        )
        padded = torch.nn.functional.pad(x, (0, model.config.max_action_dim - 2))
        reference = model.denoise_step(pad, cache, padded, t)[..., :2]
        adapter = policy.velocity(policy.encode(obs), x, t, torch.full((3,), NULL_INTENT))
    torch.testing.assert_close(adapter, reference, rtol=1e-5, atol=1e-5)


def test_the_two_cfg_branches_and_two_intents_differ(tiny_vlm):
    policy = make(tiny_vlm).eval()
    td = frames((2,))
    with torch.no_grad():
        prefix = policy.encode(obs_of(policy, td))
        x, t = torch.randn(2, 20, 2), torch.full((2,), 0.5)
        v_null = policy.velocity(prefix, x, t, torch.full((2,), NULL_INTENT))
        v_0 = policy.velocity(prefix, x, t, torch.zeros(2, dtype=torch.long))
        v_3 = policy.velocity(prefix, x, t, torch.full((2,), 3))
    assert (v_0 - v_null).abs().max() > 1e-4 and (v_3 - v_0).abs().max() > 1e-4


@pytest.mark.parametrize("precision,tolerance", [("fp32", 1e-5), ("bf16", 1e-2)])
def test_the_stored_path_log_prob_equals_its_replay(tiny_vlm, precision, tolerance):
    """The CPS sampler stores the path log-prob; the GRPO loss recomputes it (DIAL §3.4): equal under the same
    weights, in fp32 to float rounding, under bf16 autocast within its rounding (the log-probs stay fp32)."""
    policy = make(tiny_vlm).set_precision(precision)
    scenes = frames((2,))
    grouped = scenes.unsqueeze(1).expand(2, 4).clone()
    grouped[keys.INTENT] = torch.tensor([[0, 3, 5, NULL_INTENT], [1, 2, 6, 7]]).unsqueeze(-1)
    actor = IntentFlowActor(policy, "cps", noise_level=0.5, num_steps=4, cfg_weight=1.5)
    with torch.no_grad():
        out = actor(grouped, generator=torch.Generator().manual_seed(0))
    assert out[keys.ACTION_LOG_PROB].dtype == torch.float32 and torch.isfinite(out[keys.ACTION_LOG_PROB]).all()
    assert check_replay(actor, out, tolerance=tolerance) <= tolerance
    replayed = actor.get_dist(out).log_prob(out[keys.ACTION])  # with gradients, as the loss computes it
    replayed.sum().backward()
    assert policy.intent.weight.grad is not None and policy.intent.weight.grad.abs().sum() > 0


def test_the_grpo_reference_copies_only_what_trains(tiny_vlm):
    """In expert mode the frozen VLM is its own reference in the GRPO loss (share_frozen): the loss's reference owns
    the bytes of the trained parameters and the buffers, not the VLM's (at the released size 0.4 GB, not 1.8 GB)."""
    from dial_trl.objectives.grpo import MultiIntentGRPOLoss

    policy = make(tiny_vlm)
    actor = IntentFlowActor(policy, "cps", noise_level=0.5, num_steps=2)
    loss_fn = MultiIntentGRPOLoss(actor)
    actor_ptrs = {t.data_ptr() for t in TensorDict.from_module(actor).values(True, True)}
    owned = sum(r.numel() for r in loss_fn.reference_params.values(True, True) if r.data_ptr() not in actor_ptrs)
    trained = sum(p.numel() for p in policy.parameters() if p.requires_grad)
    buffers = sum(b.numel() for b in actor.buffers())
    frozen = sum(p.numel() for p in policy.parameters() if not p.requires_grad)
    assert frozen > 0 and owned == trained + buffers


def sft_step(policy, td, lr=1e-2):
    loss_fn = FlowMatchingLoss(policy)
    optimizer = torch.optim.AdamW(policy.parameters(), lr=lr)
    out = loss_fn(td)
    (out["loss_flow"] + out["loss_intent"]).backward()
    optimizer.step()
    return out


def test_expert_mode_trains_the_expert_and_leaves_the_vlm_where_it_was(tiny_vlm):
    policy = make(tiny_vlm).train()
    before = {k: v.clone() for k, v in policy.state_dict().items()}
    out = sft_step(policy, frames((6,)))
    assert torch.isfinite(out["loss_flow"])
    moved = {k for k, v in policy.state_dict().items() if not torch.equal(v, before[k])}
    vlm = {k for k in before if k.startswith("model.vlm_with_expert.vlm.")}
    assert vlm and not (moved & vlm)  # the VLM (vision tower, connector, language layers) did not move
    assert not policy.model.vlm_with_expert.vlm.training  # and stays in eval mode while the rest trains
    for part in (
        "model.vlm_with_expert.lm_expert.",
        "model.action_in_proj.",
        "model.state_proj.",
        "intent.",
        "classifier.",
    ):
        assert any(k.startswith(part) for k in moved), part


def test_lora_mode_trains_adapters_on_the_vlm_and_not_its_weights(tiny_vlm):
    pytest.importorskip("peft")
    policy = make(tiny_vlm, mode="lora", lora_rank=2).train()
    before = {k: v.clone() for k, v in policy.state_dict().items()}
    sft_step(policy, frames((6,)))
    moved = {k for k, v in policy.state_dict().items() if not torch.equal(v, before[k])}
    text = "model.vlm_with_expert.vlm.model.text_model."
    assert any(k.startswith(text) and "lora_B" in k for k in moved)  # lora_B starts at zero: it moved
    assert not any(k.startswith(text) and "lora_" not in k for k in moved)
    assert not any(k.startswith("model.vlm_with_expert.vlm.model.vision_model.") for k in moved)


def test_full_mode_trains_the_vision_tower_too(tiny_vlm):
    policy = make(tiny_vlm, mode="full").train()
    before = {k: v.clone() for k, v in policy.state_dict().items()}
    sft_step(policy, frames((6,)))
    assert any(
        k.startswith("model.vlm_with_expert.vlm.model.vision_model.") and not torch.equal(v, before[k])
        for k, v in policy.state_dict().items()
    )


def test_gradient_checkpointing_gives_the_same_gradients(tiny_vlm):
    grads = []
    for checkpointing in (False, True):
        policy = make(tiny_vlm, grad_checkpointing=checkpointing).train()
        td = frames((4,))
        loss_fn = FlowMatchingLoss(policy)
        torch.manual_seed(5)
        out = loss_fn(td)
        (out["loss_flow"] + out["loss_intent"]).backward()
        grads.append({n: p.grad.clone() for n, p in policy.named_parameters() if p.grad is not None})
    assert grads[0].keys() == grads[1].keys() and grads[0]
    for n in grads[0]:
        torch.testing.assert_close(grads[1][n], grads[0][n], rtol=1e-4, atol=1e-6)


def test_a_recipe_checkpoint_and_a_pretrained_export_rebuild_the_same_policy(tiny_vlm, tmp_path):
    from dial_trl.policy.pretrained import SmolVLAPolicyConfig, from_pretrained, save_pretrained
    from dial_trl.runtime.checkpoint import save_checkpoint
    from dial_trl.runtime.policy_io import make_policy, policy_from_checkpoint

    model_config = {"policy": "smolvla", "image_keys": [keys.BEV], "vla": {"vlm": str(tiny_vlm), "build_tiny": False}}
    torch.manual_seed(0)
    policy = make_policy(model_config, normalizer())
    sft_step(policy, frames((4,)))
    policy.eval()
    td = frames((3,), seed=2)
    x, t, c = torch.randn(3, 20, 2), torch.rand(3), td[keys.INTENT]
    with torch.no_grad():
        want = policy.velocity(policy.encode(obs_of(policy, td)), x, t, c)
    save_checkpoint(tmp_path / "last.pt", {"kind": "sft", "model": policy.state_dict(), "model_config": model_config})
    rebuilt, _ = policy_from_checkpoint(tmp_path / "last.pt", kind="sft")
    directory = save_pretrained(
        policy, tmp_path / "pretrained_model", SmolVLAPolicyConfig.from_model_config(model_config)
    )
    exported, config = from_pretrained(directory)
    assert (
        isinstance(config, SmolVLAPolicyConfig)
        and json.loads((directory / "config.json").read_text())["type"] == config.type
    )
    for other in (rebuilt.eval(), exported):
        with torch.no_grad():
            got = other.velocity(other.encode(obs_of(other, td)), x, t, c)
        torch.testing.assert_close(got, want, rtol=0, atol=0)


def test_building_it_opens_no_connection(tiny_vlm, monkeypatch):
    def refuse(*args, **kwargs):
        raise AssertionError("the SmolVLA adapter opened a network connection")

    monkeypatch.setattr(socket.socket, "connect", refuse)
    monkeypatch.setattr(socket, "create_connection", refuse)
    policy = make_vla_policy({"image_keys": [keys.BEV], "vla": {"vlm": str(tiny_vlm)}}, normalizer())
    with torch.no_grad():
        policy.encode(obs_of(policy, frames((1,))))


@pytest.mark.parametrize("field", ["vlm", "weights"])
def test_a_missing_directory_is_one_line_naming_it(tiny_vlm, tmp_path, field):
    gone = tmp_path / "no_such_dir"
    kwargs = {"vlm": tiny_vlm, field: gone}
    with pytest.raises(ValueError) as err:
        SmolVLAFlowPolicy(normalizer(), **kwargs)
    assert str(gone) in str(err.value) and "\n" not in str(err.value)
    hub_id = "HuggingFaceTB/SmolVLM2-500M-Video-Instruct"  # a hub id is refused the same way, never fetched
    with pytest.raises(ValueError, match="no local directory"):
        SmolVLAFlowPolicy(normalizer(), vlm=hub_id)


def write_smolvla_dir(directory, source, **config):
    """A SmolVLA policy directory as LeRobot saves one: config.json and model.safetensors with ``model.`` keys."""
    from safetensors.torch import save_file

    directory.mkdir()
    tensors = {f"model.{k}": v.contiguous() for k, v in source.model.state_dict().items()}
    tensors["model.state_proj.weight"] = torch.randn(64, 32)  # SmolVLA's 32-wide state input
    tensors["model.state_proj.bias"] = torch.randn(64)
    save_file(tensors, str(directory / "model.safetensors"))
    (directory / "config.json").write_text(json.dumps({"type": "smolvla", "num_vlm_layers": 16, **config}))
    return directory


def test_smolvla_weights_load_except_a_state_projection_of_another_width(tiny_vlm, tmp_path):
    from safetensors.torch import load_file

    weights = write_smolvla_dir(tmp_path / "smolvla", make(tiny_vlm, seed=7))
    policy = make(tiny_vlm, seed=8, weights=weights)
    assert policy.loaded_weights["fresh"] == ["state_proj.weight"]  # [64, 32] in the file, [64, 97] here
    saved = {k.removeprefix("model."): v for k, v in load_file(str(weights / "model.safetensors")).items()}
    mine = policy.model.state_dict()
    assert sorted(policy.loaded_weights["loaded"]) == sorted(k for k in mine if k != "state_proj.weight")
    for k in policy.loaded_weights["loaded"]:
        assert torch.equal(mine[k], saved[k]), k
    assert mine["state_proj.weight"].shape == (64, STATE_INPUT)  # seed 8's fresh projection


def test_smolvla_weights_of_another_architecture_are_refused(tiny_vlm, tmp_path):
    weights = write_smolvla_dir(tmp_path / "smolvla", make(tiny_vlm), expert_width_multiplier=0.5)
    with pytest.raises(ValueError, match=r"expert_width_multiplier 0\.5 \(here 0\.75\)"):
        make(tiny_vlm, weights=weights)


def test_the_intent_classifier_pools_only_real_prefix_tokens(tiny_vlm):
    policy = make(tiny_vlm).eval()
    with torch.no_grad():
        prefix = policy.encode(obs_of(policy, frames((2,))))
        padded = torch.cat([prefix, torch.zeros(2, 3, prefix.shape[-1])], dim=1)  # three masked tokens appended
        hidden = policy.layout.hidden_of(prefix)
        by_hand = policy.classifier.net(hidden.mean(dim=1))
        torch.testing.assert_close(policy.intent_logits(padded), by_hand)
        assert math.isfinite(float(policy.intent_logits(torch.zeros_like(prefix)).sum()))  # an all-masked prefix


@pytest.mark.slow
def test_both_recipes_run_end_to_end_on_the_tiny_vla(smoke_benchmark, tmp_path):
    """``python recipes/sft.py --preset smoke-vla`` then ``python recipes/grpo_multi_intent.py --preset smoke-vla``,
    as subprocesses, offline: SFT builds the tiny VLM where it is missing; GRPO passes its replay check and moves the
    action expert, never the frozen VLM."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    from dial_trl.runtime.checkpoint import load_checkpoint

    root = Path(__file__).resolve().parents[2]
    env = {**os.environ, "WANDB_MODE": "offline", "HF_HUB_OFFLINE": "1"}
    sft_dir, grpo_dir = tmp_path / "sft", tmp_path / "grpo"
    common = ["--preset", "smoke-vla", "--run.wandb", "false"]
    sft = [
        *common,
        "--data.dataset",
        str(smoke_benchmark),
        "--run.dir",
        str(sft_dir),
        "--model.vla.vlm",
        str(tmp_path / "vlm"),
    ]
    grpo = [*common, "--init.sft_checkpoint", str(sft_dir / "checkpoints" / "last.pt"), "--run.dir", str(grpo_dir)]
    for recipe, argv in (("sft", sft), ("grpo_multi_intent", grpo)):
        done = subprocess.run(
            [sys.executable, f"recipes/{recipe}.py", *argv],
            cwd=root,
            capture_output=True,
            text=True,
            env=env,
            timeout=600,
        )
        assert done.returncode == 0, done.stderr[-3000:]
    assert "replay check passed" in done.stdout + done.stderr
    assert (tmp_path / "vlm" / "config.json").is_file() and (grpo_dir / "checkpoints" / "pretrained_model").is_dir()
    before = load_checkpoint(sft_dir / "checkpoints" / "last.pt")["model"]
    after = load_checkpoint(grpo_dir / "checkpoints" / "last.pt")["model"]
    moved = {k for k in before if not torch.equal(before[k], after[k])}
    assert any(k.startswith("model.vlm_with_expert.lm_expert.") for k in moved)
    assert not any(k.startswith("model.vlm_with_expert.vlm.") for k in moved)


def test_every_camera_goes_through_the_vision_tower(tiny_vlm):
    """WOD-E2E's three front cameras: four image tokens each in the prefix (12 + a two-word prompt + the state),
    and each camera's pixels reach the velocity."""
    cams = ("observation.images.front_left", "observation.images.front", "observation.images.front_right")
    policy = make(tiny_vlm, image_keys=cams).eval()
    g = torch.Generator().manual_seed(4)
    td = frames((2,))
    for c in cams:
        td.set(c, torch.randint(0, 256, (2, 3, 40, 60), generator=g, dtype=torch.uint8))
    obs = {k: td.get(k) for k in policy.observation_keys}
    x, t, c = torch.randn(2, 20, 2), torch.full((2,), 0.5), torch.zeros(2, dtype=torch.long)
    with torch.no_grad():
        prefix = policy.encode(obs)
        assert prefix.shape[1] == 3 * 4 + 2 + 1
        v = policy.velocity(prefix, x, t, c)
        for cam in cams:
            other = {**obs, cam: 255 - obs[cam]}
            assert (policy.velocity(policy.encode(other), x, t, c) - v).abs().max() > 1e-6, cam
