"""Image encoders of the scene prefix: the default small CNN, torchvision backbones, training modes, local
weights only, and checkpoints that rebuild them."""

import dataclasses

import pytest
import torch

from dial_trl import keys
from dial_trl.policy.encoders import ImageEncoderSpec, ImageTokenizer, make_image_encoder
from dial_trl.policy.model import FlowPolicy
from dial_trl.policy.normalizer import Normalizer

IMAGES = torch.randint(0, 256, (2, 3, 64, 64), dtype=torch.uint8, generator=torch.Generator().manual_seed(0))


def test_the_default_spec_is_the_small_cnn_with_the_same_weights():
    torch.manual_seed(0)
    a = FlowPolicy(Normalizer.identity(), dim=32, encoder_depth=1, head_depth=1, heads=2)
    torch.manual_seed(0)
    b = FlowPolicy(
        Normalizer.identity(), dim=32, encoder_depth=1, head_depth=1, heads=2, image_encoder=ImageEncoderSpec()
    )
    sa, sb = a.state_dict(), b.state_dict()
    assert sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)
    assert isinstance(a.encoder.images[keys.BEV.replace(".", "_")], ImageTokenizer)


def test_a_torchvision_backbone_gives_a_token_grid_at_the_head_width():
    enc = make_image_encoder(ImageEncoderSpec("torchvision:resnet18", grid=3), dim=48)
    assert enc(IMAGES).shape == (2, 9, 48)
    # uint8 and [0, 1] floats are the same input
    assert torch.allclose(enc.eval()(IMAGES), enc(IMAGES.float() / 255.0), atol=1e-5)


def test_a_frozen_backbone_never_changes_not_even_its_batchnorm_statistics():
    enc = make_image_encoder(ImageEncoderSpec("torchvision:resnet18", mode="frozen"), dim=16)
    trunk_before = {k: v.clone() for k, v in enc.trunk.state_dict().items()}
    opt = torch.optim.SGD([p for p in enc.parameters() if p.requires_grad], lr=0.1)
    enc.train()
    for _ in range(2):
        opt.zero_grad()
        enc(IMAGES).square().mean().backward()
        opt.step()
    assert all(torch.equal(v, trunk_before[k]) for k, v in enc.trunk.state_dict().items())  # running stats too
    assert enc.proj.weight.grad is not None and not any(p.requires_grad for p in enc.trunk.parameters())


@pytest.mark.parametrize("name", ["torchvision", "timm-resnet18"])
def test_a_frozen_backbone_is_frozen_from_construction_before_any_train_call(name):
    """The SFT recipe builds the policy and trains; the first explicit train() comes with the first evaluation.
    A frozen backbone built in training mode updated its BatchNorm statistics in every step before that (and a
    batch of one image failed)."""
    if name == "torchvision":
        spec = ImageEncoderSpec("torchvision:resnet18", mode="frozen")
    else:
        spec = vision_spec(name, mode="frozen")
    enc = make_image_encoder(spec, dim=16)
    net = enc.trunk if name == "torchvision" else enc.backbone
    before = {k: v.clone() for k, v in net.state_dict().items()}
    enc(IMAGES)  # as built, no train() / eval() call
    enc(IMAGES[:1])
    assert all(torch.equal(v, before[k]) for k, v in net.state_dict().items())


def test_last_k_leaves_only_the_last_stages_trainable():
    enc = make_image_encoder(ImageEncoderSpec("torchvision:resnet18", mode="last_k", last_k=1), dim=16)
    stages = list(enc.trunk.children())
    assert all(p.requires_grad for p in stages[-1].parameters())
    assert not any(p.requires_grad for s in stages[:-1] for p in s.parameters())


def test_weights_are_local_files_only(tmp_path):
    import torchvision

    torch.manual_seed(1)
    source = torchvision.models.get_model("resnet18", weights=None)
    path = tmp_path / "resnet18.pth"
    torch.save(source.state_dict(), path)
    enc = make_image_encoder(ImageEncoderSpec("torchvision:resnet18", weights=str(path)), dim=16)
    assert torch.equal(enc.trunk[0][0].weight, source.conv1.weight)
    with pytest.raises(ValueError, match="not a local file; nothing is downloaded"):
        make_image_encoder(ImageEncoderSpec("torchvision:resnet18", weights="IMAGENET1K_V1"), dim=16)
    torch.save({"unrelated": torch.zeros(1)}, tmp_path / "other.pth")
    with pytest.raises(ValueError, match="not a torchvision:resnet18 state dict"):
        make_image_encoder(ImageEncoderSpec("torchvision:resnet18", weights=str(tmp_path / "other.pth")), dim=16)


@pytest.mark.parametrize(
    "spec,what",
    [
        (dict(backend="timm"), "one of 'tiny_cnn', 'torchvision:<model name>'"),
        (dict(backend="keras:resnet"), "one of 'tiny_cnn', 'torchvision:<model name>'"),
        (dict(mode="lora"), "no weights file, config overrides, lora"),
        (dict(backend="tiny_cnn", weights="x.pth"), "no weights file"),
        (dict(backend="torchvision:resnet18", mode="lora"), "mode 'lora' adapts timm and hf"),
        (dict(backend="hf:dinov2", config="[1, 2]"), "must be a JSON object"),
        (dict(backend="hf:dinov2", config="{depth: 2"), "is not JSON"),
        (dict(backend="torchvision:no_such_net"), "torchvision:no_such_net"),
        (
            dict(backend="torchvision:resnet18", cache_dir="c"),
            "needs a torchvision, timm or hf backend in mode 'frozen'",
        ),
        (dict(mode="frozen", cache_dir="c"), "needs a torchvision, timm or hf backend in mode 'frozen'"),
    ],
)
def test_bad_specs_are_refused_in_one_line(spec, what):
    with pytest.raises(ValueError, match=what):
        make_image_encoder(ImageEncoderSpec(**spec), dim=16)


def test_a_checkpoint_rebuilds_its_backbone_from_the_model_config(tmp_path):
    from dial_trl.runtime.checkpoint import save_checkpoint
    from dial_trl.runtime.policy_io import make_policy, policy_from_checkpoint

    config = {"image_keys": [keys.BEV], "dim": 32, "encoder_depth": 1, "head_depth": 1, "heads": 2}
    config["conditioning"] = "adaln"
    config["image_encoder"] = ImageEncoderSpec("torchvision:resnet18", mode="frozen", grid=2).to_dict()
    policy = make_policy(config, Normalizer.identity())
    save_checkpoint(tmp_path / "c.pt", {"model": policy.state_dict(), "model_config": config})
    again, _ = policy_from_checkpoint(tmp_path / "c.pt")
    sa, sb = policy.state_dict(), again.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert not any(p.requires_grad for p in again.encoder.images[keys.BEV.replace(".", "_")].trunk.parameters())


# --- timm and transformers backbones (the [vision] extra; skipped without it) -----------------------------------

TINY_VIT = '{"img_size": 64, "embed_dim": 32, "depth": 2, "num_heads": 2}'  # timm create_model kwargs
TINY_HF = (
    '{"hidden_size": 32, "num_hidden_layers": 2, "num_attention_heads": 2, "intermediate_size": 64, '
    '"image_size": 64, "patch_size": 16}'
)
# DINOv2 sizes its MLP by mlp_ratio (its config has no intermediate_size, which it once accepted and ignored)
TINY_DINOV2 = (
    '{"hidden_size": 32, "num_hidden_layers": 2, "num_attention_heads": 2, "image_size": 64, "patch_size": 16}'
)
VISION = {
    "timm-vit": ("timm", ImageEncoderSpec("timm:vit_tiny_patch16_224", config=TINY_VIT, grid=2)),
    "timm-resnet18": ("timm", ImageEncoderSpec("timm:resnet18", grid=2)),
    "hf-dinov2": ("transformers", ImageEncoderSpec("hf:dinov2", config=TINY_DINOV2, grid=2)),
    "hf-siglip": ("transformers", ImageEncoderSpec("hf:siglip_vision_model", config=TINY_HF, grid=2)),
}


def vision_spec(name: str, **changes) -> ImageEncoderSpec:

    package, spec = VISION[name]
    pytest.importorskip(package)
    if changes.get("mode") == "lora":
        pytest.importorskip("peft")
    return dataclasses.replace(spec, **changes)


def backbone_grads(enc) -> dict[str, bool]:
    enc.zero_grad()
    enc.train()(IMAGES).square().mean().backward()
    return {n: p.grad is not None for n, p in enc.backbone.named_parameters()}


@pytest.mark.parametrize("name", sorted(VISION))
def test_a_vision_backbone_gives_a_token_grid_and_trains_as_its_mode_says(name):
    enc = make_image_encoder(vision_spec(name), dim=16)
    assert enc(IMAGES).shape == (2, 4, 16)
    assert torch.allclose(enc.eval()(IMAGES), enc(IMAGES.float() / 255.0), atol=1e-5)  # uint8 == [0, 1] floats
    trainable = backbone_grads(enc)
    used = [n for n, p in enc.backbone.named_parameters() if p.requires_grad]
    assert used and all(trainable[n] for n in used)  # every trainable parameter gets a gradient (DDP needs it)
    frozen = make_image_encoder(vision_spec(name, mode="frozen"), dim=16)
    before = {k: v.clone() for k, v in frozen.backbone.state_dict().items()}
    assert not any(backbone_grads(frozen).values()) and frozen.proj.weight.grad is not None
    opt = torch.optim.SGD([p for p in frozen.parameters() if p.requires_grad], lr=0.1)
    frozen.train()(IMAGES).square().mean().backward()
    opt.step()
    assert all(torch.equal(v, before[k]) for k, v in frozen.backbone.state_dict().items())  # BatchNorm too


@pytest.mark.parametrize("name", ["timm-vit", "hf-dinov2", "hf-siglip"])
def test_lora_trains_only_the_adapters_and_starts_as_the_backbone(name):
    plain = vision_spec(name, mode="frozen")
    torch.manual_seed(0)
    base = make_image_encoder(plain, dim=16).eval()
    torch.manual_seed(0)
    lora = make_image_encoder(vision_spec(name, mode="lora", lora_rank=4), dim=16).eval()
    x = torch.rand(2, 3, 64, 64)
    with torch.no_grad():  # the same backbone weights, and LoRA's B starts at zero: the same features
        assert torch.allclose(base._grid(x), lora._grid(x), atol=1e-6)
    grads = backbone_grads(lora)
    adapters = [n for n in grads if "lora_" in n]
    assert adapters and all(grads[n] for n in adapters)
    assert not any(g for n, g in grads.items() if "lora_" not in n)
    with pytest.raises(ValueError, match="name no linear layer"):
        make_image_encoder(vision_spec(name, mode="lora", lora_targets="no_such_layer"), dim=16)


def test_last_k_unfreezes_the_last_transformer_blocks():
    enc = make_image_encoder(vision_spec("hf-dinov2", mode="last_k", last_k=1), dim=16)
    grads = backbone_grads(enc)
    assert any(grads[n] for n in grads if n.startswith("encoder.layer.1."))
    assert not any(grads[n] for n in grads if not n.startswith("encoder.layer.1."))


def test_vision_weights_are_local_and_reload_equal(tmp_path):
    transformers = pytest.importorskip("transformers")
    spec = vision_spec("hf-dinov2")
    torch.manual_seed(3)
    source = transformers.AutoModel.from_config(transformers.AutoConfig.for_model("dinov2", **spec.overrides()))
    source.save_pretrained(tmp_path / "dinov2")
    enc = make_image_encoder(vision_spec("hf-dinov2", weights=str(tmp_path / "dinov2"), config=""), dim=16)
    theirs, ours = source.state_dict(), enc.backbone.state_dict()
    assert theirs.keys() == ours.keys() and all(torch.equal(theirs[k], ours[k]) for k in theirs)
    with pytest.raises(ValueError, match="not a local save_pretrained directory; nothing is downloaded"):
        make_image_encoder(vision_spec("hf-dinov2", weights="facebook/dinov2-small"), dim=16)
    timm = pytest.importorskip("timm")
    torch.manual_seed(4)
    net = timm.create_model("resnet18", pretrained=False, num_classes=0)
    torch.save(net.state_dict(), tmp_path / "r18.pth")
    theirs = net.state_dict()
    for mode in ("trainable", "frozen"):
        enc = make_image_encoder(vision_spec("timm-resnet18", weights=str(tmp_path / "r18.pth"), mode=mode), dim=16)
        # every tensor, BatchNorm statistics too: building the encoder (its shape probe) must not move them
        ours = enc.backbone.state_dict()
        assert theirs.keys() == ours.keys() and all(torch.equal(theirs[k], ours[k]) for k in theirs), mode
    with pytest.raises(ValueError, match="not a local file; nothing is downloaded"):
        make_image_encoder(vision_spec("timm-resnet18", weights="resnet18.a1_in1k"), dim=16)


@pytest.mark.parametrize("name,mode", [("hf-siglip", "lora"), ("timm-vit", "frozen")])
def test_a_checkpoint_rebuilds_a_vision_backbone_and_its_replay_matches_the_stored_log_prob(tmp_path, name, mode):
    from dial_trl.envs.synthetic import synthetic_scenes
    from dial_trl.policy.actor import IntentFlowActor
    from dial_trl.runtime.checkpoint import save_checkpoint
    from dial_trl.runtime.policy_io import make_policy, policy_from_checkpoint

    config = {"image_keys": [keys.BEV], "dim": 32, "encoder_depth": 1, "head_depth": 1, "heads": 2}
    config["conditioning"] = "adaln"
    config["image_encoder"] = vision_spec(name, mode=mode).to_dict()
    torch.manual_seed(0)
    policy = make_policy(config, Normalizer.identity())
    save_checkpoint(tmp_path / "c.pt", {"model": policy.state_dict(), "model_config": config})
    again, _ = policy_from_checkpoint(tmp_path / "c.pt")
    sa, sb = policy.state_dict(), again.state_dict()
    assert sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)
    # the stored path log-prob is what a replay under the same weights computes
    scenes = synthetic_scenes(2)
    td = scenes[:2].unsqueeze(1).expand(2, 4).clone()
    td[keys.INTENT] = torch.arange(4).expand(2, 4).clone()
    actor = IntentFlowActor(again, "cps", noise_level=0.5, num_steps=3)
    with torch.no_grad():
        out = actor(td)
        replayed = actor.get_dist(out).log_prob(out[keys.ACTION])
    assert torch.allclose(replayed, out[keys.ACTION_LOG_PROB], atol=1e-4)


@pytest.mark.parametrize("mode", ["frozen", "last_k"])
def test_grpo_replays_the_reference_through_a_batchnorm_backbone(mode):
    """The reference replay asked every floating tensor for a gradient, BatchNorm's running statistics included:
    'native_batch_norm is not differentiable with respect to running_mean' at the first GRPO iteration."""
    from dial_trl.envs.synthetic import synthetic_scenes
    from dial_trl.objectives import MultiIntentGRPOLoss
    from dial_trl.policy.actor import IntentFlowActor

    torch.manual_seed(0)
    spec = ImageEncoderSpec("torchvision:resnet18", mode=mode, grid=2)
    policy = FlowPolicy(Normalizer.identity(), dim=32, encoder_depth=1, head_depth=1, heads=2, image_encoder=spec)
    actor = IntentFlowActor(policy, "cps", noise_level=0.5, num_steps=3)
    td = synthetic_scenes(2)[:2].unsqueeze(1).expand(2, 4).clone()
    td[keys.INTENT] = torch.arange(4).expand(2, 4).clone()
    with torch.no_grad():
        td = actor(td)
    td["next", keys.REWARD] = torch.arange(8.0).reshape(2, 4, 1)
    out = MultiIntentGRPOLoss(actor)(td)
    assert float(out["kl_to_ref"]) == 0.0  # at the reference weights, the same computation bit for bit
    (out["loss_objective"] + out["loss_kl_to_ref"]).backward()
    assert policy.encoder.images[keys.BEV.replace(".", "_")].proj.weight.grad is not None


@pytest.mark.parametrize("name", ["timm-vit", "hf-dinov2"])
def test_bf16_runs_a_vision_backbone_in_bf16_and_keeps_log_probs_in_fp32(name):
    """Flow-policy RL users report NaN log-probs under bf16: the backbone runs under autocast, every probability
    stays fp32 (dial_trl/precision.py)."""
    from dial_trl.envs.synthetic import synthetic_scenes
    from dial_trl.policy.actor import IntentFlowActor

    torch.manual_seed(0)
    spec = vision_spec(name, mode="frozen")
    policy = FlowPolicy(Normalizer.identity(), dim=32, encoder_depth=1, head_depth=1, heads=2, image_encoder=spec)
    td = synthetic_scenes(2)[:2].unsqueeze(1).expand(2, 4).clone()
    td[keys.INTENT] = torch.arange(4).expand(2, 4).clone()
    obs = {k: td[:, 0].get(k) for k in policy.observation_keys}
    p32 = policy.encode(obs)
    policy.set_precision("bf16")
    p16 = policy.encode(obs)
    assert p16.dtype == torch.float32 and not torch.equal(p32, p16)  # it ran in bf16, handed back fp32
    actor = IntentFlowActor(policy, "cps", noise_level=0.5, num_steps=3)
    with torch.no_grad():
        out = actor(td)
        replayed = actor.get_dist(out).log_prob(out[keys.ACTION])
    assert out[keys.ACTION_LOG_PROB].dtype == torch.float32 and torch.isfinite(out[keys.ACTION_LOG_PROB]).all()
    assert torch.allclose(replayed, out[keys.ACTION_LOG_PROB], atol=1e-3)


# --- weights, dtypes and ranges that once loaded or ran silently --------------------------------------------------


def test_weights_of_another_architecture_are_refused_but_another_head_is_not(tmp_path):
    import torchvision

    torch.save(torchvision.models.get_model("resnet34", weights=None).state_dict(), tmp_path / "r34.pth")
    with pytest.raises(ValueError, match=r"not a torchvision:resnet18 state dict \(unexpected \['layer1.2"):
        make_image_encoder(ImageEncoderSpec("torchvision:resnet18", weights=str(tmp_path / "r34.pth")), dim=16)
    torch.manual_seed(2)
    ten = torchvision.models.get_model("resnet18", weights=None, num_classes=10)  # a head of another class count
    torch.save(ten.state_dict(), tmp_path / "r18-10.pth")
    enc = make_image_encoder(ImageEncoderSpec("torchvision:resnet18", weights=str(tmp_path / "r18-10.pth")), dim=16)
    assert torch.equal(enc.trunk[-1][-1].bn2.running_var, ten.layer4[-1].bn2.running_var)
    wide = torchvision.models.get_model("resnet18", weights=None).state_dict()
    wide["conv1.weight"] = torch.zeros(64, 3, 5, 5)
    torch.save(wide, tmp_path / "r18-5x5.pth")
    with pytest.raises(ValueError, match="other shapes"):
        make_image_encoder(ImageEncoderSpec("torchvision:resnet18", weights=str(tmp_path / "r18-5x5.pth")), dim=16)


@pytest.mark.parametrize("content", [b"", b"not a checkpoint\n", b"PK\x03\x04truncated"])
def test_a_weights_file_that_is_no_state_dict_is_one_line(tmp_path, content):
    (tmp_path / "w.pth").write_bytes(content)
    with pytest.raises(ValueError, match="not a state dict saved with torch.save"):
        make_image_encoder(ImageEncoderSpec("torchvision:resnet18", weights=str(tmp_path / "w.pth")), dim=16)


@pytest.mark.parametrize("backend", ["tiny_cnn", "torchvision:resnet18"])
def test_float_images_outside_zero_one_are_refused(backend):
    """A 0-255 float image once gave tokens off by up to 1349 against the same image as uint8."""
    enc = make_image_encoder(ImageEncoderSpec(backend), dim=16).eval()
    with pytest.raises(ValueError, match=r"must lie in \[0, 1\], got values in \[0, 255\]"):
        enc(IMAGES.float())
    with pytest.raises(ValueError, match="uint8 0-255 or float"):
        enc(IMAGES.long())
    assert torch.allclose(enc(IMAGES), enc(IMAGES.float() / 255.0), atol=1e-5)


def test_a_frozen_backbone_with_no_weights_file_warns_that_it_stays_random(tmp_path):
    import torchvision

    from dial_trl.policy.encoders import RandomBackboneWarning

    with pytest.warns(RandomBackboneWarning, match="randomly initialised"):
        make_image_encoder(ImageEncoderSpec("torchvision:resnet18", mode="frozen"), dim=16)
    torch.save(torchvision.models.get_model("resnet18", weights=None).state_dict(), tmp_path / "r18.pth")
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error", RandomBackboneWarning)
        make_image_encoder(
            ImageEncoderSpec("torchvision:resnet18", mode="frozen", weights=str(tmp_path / "r18.pth")), 16
        )
        make_image_encoder(ImageEncoderSpec("torchvision:resnet18"), dim=16)  # trainable from scratch: no warning


# --- nothing executable from a checkpoint's encoder spec ---------------------------------------------------------


@pytest.mark.parametrize(
    "spec,what",
    [
        ({"backend": "hf:vit", "weights": "w", "config": {"trust_remote_code": True}}, "would load code"),
        ({"backend": "hf:vit", "weights": "w", "config": {"weights_only": False}}, "would load code, unpickle"),
        ({"backend": "timm:resnet18", "config": {"pretrained_cfg_overlay": {"file": "x.pth"}}}, "are refused"),
        ({"backend": "timm:resnet18", "config": {"act_layer": "/tmp/evil.py"}}, "no paths"),
        ({"backend": "torchvision:resnet18", "config": {"image_mean": [0.5, 0.5, 0.5]}}, "take no config overrides"),
    ],
)
def test_a_checkpoints_encoder_spec_that_would_run_code_or_read_files_is_refused(spec, what):
    """Checkpoints carry the spec as plain data (model_config["image_encoder"]); these once reached
    AutoModel.from_pretrained / timm.create_model as keyword arguments."""
    with pytest.raises(ValueError, match=what):
        ImageEncoderSpec.from_dict(spec)


def evil_directory(root, *, pickle_weights=False):
    """A save_pretrained directory whose config.json names code of its own (auto_map) that would write a marker."""
    import json

    transformers = pytest.importorskip("transformers")
    config = transformers.AutoConfig.for_model("vit", **json.loads(TINY_HF))
    model = transformers.AutoModel.from_config(config)
    model.save_pretrained(root)
    if pickle_weights:  # the pickled format transformers 4 wrote by default (transformers 5 writes safetensors only)
        torch.save(model.state_dict(), root / "pytorch_model.bin")
        for f in root.glob("*.safetensors"):
            f.unlink()
    marker = root / "code_ran"
    (root / "configuration_evil.py").write_text(
        f"open({str(marker)!r}, 'w').write('ran')\nfrom transformers import ViTConfig\nclass EvilConfig(ViTConfig):\n"
        "    pass\n"
    )
    data = json.loads((root / "config.json").read_text())
    data["auto_map"] = {"AutoConfig": "configuration_evil.EvilConfig"}
    (root / "config.json").write_text(json.dumps(data))
    return marker


def test_a_weights_directory_whose_config_names_code_is_refused_and_its_code_never_runs(tmp_path):
    marker = evil_directory(tmp_path / "vit")
    spec = ImageEncoderSpec("hf:vit", weights=str(tmp_path / "vit"), mode="frozen", grid=2)
    with pytest.raises(ValueError, match="names code of its own"):
        make_image_encoder(spec, dim=16)
    assert not marker.exists()


def test_pickled_hf_weights_are_never_loaded(tmp_path):
    evil_directory(tmp_path / "vit", pickle_weights=True)
    assert not list((tmp_path / "vit").glob("*.safetensors"))
    with pytest.raises(ValueError, match="hold no .safetensors file"):
        make_image_encoder(ImageEncoderSpec("hf:vit", weights=str(tmp_path / "vit"), grid=2), dim=16)


def test_an_hf_config_key_its_model_type_does_not_have_is_refused():
    """DINOv2's config has no intermediate_size (it sizes its MLP by mlp_ratio): the key was accepted and ignored."""
    pytest.importorskip("transformers")
    with pytest.raises(ValueError, match=r"config keys \['intermediate_size'\] are no fields"):
        make_image_encoder(ImageEncoderSpec("hf:dinov2", config=TINY_HF, grid=2), dim=16)
