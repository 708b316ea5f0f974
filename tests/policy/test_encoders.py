"""Image encoders of the scene prefix: the default small CNN, torchvision backbones, training modes, local
weights only, and checkpoints that rebuild them."""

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
        (dict(backend="timm:vit_small"), "one of 'tiny_cnn' or 'torchvision:"),
        (dict(mode="lora"), "mode 'lora'"),
        (dict(backend="tiny_cnn", weights="x.pth"), "takes no weights file"),
        (dict(backend="torchvision:no_such_net"), "torchvision:no_such_net"),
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
