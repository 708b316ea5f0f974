"""The disk cache of a frozen backbone's features (dial_trl/policy/feature_cache.py)."""

import dataclasses

import torch

from dial_trl.policy.encoders import ImageEncoderSpec, make_image_encoder
from dial_trl.policy.feature_cache import image_key

from .test_encoders import IMAGES


def test_a_frozen_backbones_cached_features_equal_recomputed_ones_and_follow_its_weights(tmp_path):
    """Each image's features are computed once and then read back bit for bit; the tokens equal those of the same
    encoder without a cache; other weights (a loaded state dict) get another namespace, never stale features."""
    spec = ImageEncoderSpec("torchvision:resnet18", mode="frozen", grid=2)
    torch.manual_seed(0)
    plain = make_image_encoder(spec, dim=16).eval()
    cached = make_image_encoder(dataclasses.replace(spec, cache_dir=str(tmp_path / "cache")), dim=16).eval()
    cached.load_state_dict(plain.state_dict())
    batch = torch.cat([IMAGES, IMAGES[:1]])  # one image twice: computed once
    with torch.no_grad():
        first = cached(batch)
        assert (cached.cache.misses, cached.cache.hits) == (IMAGES.shape[0], 1)
        files = sorted((tmp_path / "cache").rglob("*.npz"))
        assert len(files) == IMAGES.shape[0] and files[0].stem in {image_key(i) for i in IMAGES}
        again = cached(batch)
        assert cached.cache.misses == IMAGES.shape[0]  # nothing recomputed
        assert torch.equal(first, again)
        torch.testing.assert_close(first, plain(batch), rtol=1e-4, atol=1e-5)
        # a damaged entry is computed again and rewritten
        files[0].write_bytes(b"not an array")
        torch.testing.assert_close(cached(batch), first, rtol=1e-4, atol=1e-5)  # recomputed in a batch of one
        assert cached.cache.misses == IMAGES.shape[0] + 1
        # new backbone weights: a new namespace, features of the new weights
        namespace = cached.cache_namespace()
        other = make_image_encoder(spec, dim=16).eval()
        other.trunk[0][0].weight.add_(1.0)
        state = {**cached.state_dict(), **{k: v for k, v in other.state_dict().items() if k.startswith("trunk.")}}
        cached.load_state_dict(state)
        assert cached.cache_namespace() != namespace
        plain.load_state_dict(state)
        torch.testing.assert_close(cached(IMAGES), plain(IMAGES), rtol=1e-4, atol=1e-5)
    # gradients still reach the projection and positions, never the backbone
    cached.train()
    cached(IMAGES).square().mean().backward()
    assert cached.proj.weight.grad is not None and cached.pos.grad is not None
    assert all(p.grad is None for p in cached.trunk.parameters())


def test_a_config_override_gets_its_own_namespace(tmp_path):
    """A timm backbone built with the same weights but another activation (a config override) computes other
    features; it shared the first run's namespace and was served its features."""
    import pytest

    pytest.importorskip("timm")
    base = '{"img_size": 64, "embed_dim": 32, "depth": 2, "num_heads": 2'
    gelu = ImageEncoderSpec("timm:vit_tiny_patch16_224", config=base + "}", grid=2, mode="frozen")
    relu = dataclasses.replace(gelu, config=base + ', "act_layer": "relu"}')
    encoders = []
    for spec in (gelu, relu):
        torch.manual_seed(0)  # the same weights (an activation has none)
        encoders.append(make_image_encoder(dataclasses.replace(spec, cache_dir=str(tmp_path)), dim=16).eval())
    a, b = encoders
    assert all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values(), strict=True))
    assert a.cache_namespace() != b.cache_namespace()
    torch.manual_seed(0)
    plain = make_image_encoder(relu, dim=16).eval()  # the relu backbone without a cache
    with torch.no_grad():
        assert not torch.allclose(a(IMAGES), plain(IMAGES), atol=1e-3)  # the override changes the features
        torch.testing.assert_close(b(IMAGES), plain(IMAGES), rtol=1e-4, atol=1e-5)
    assert b.cache.misses == IMAGES.shape[0] and b.cache.hits == 0


def test_a_damaged_or_misplaced_entry_is_computed_again(tmp_path):
    """An entry with a flipped byte, or another frame's entry copied over it, was served as a hit; each is now
    recomputed and rewritten, and a wrong-shape entry does not raise."""
    import numpy as np

    spec = ImageEncoderSpec("torchvision:resnet18", mode="frozen", grid=2, cache_dir=str(tmp_path))
    torch.manual_seed(0)
    enc = make_image_encoder(spec, dim=16).eval()
    with torch.no_grad():
        first = enc(IMAGES)
        ns = enc.cache_namespace()
        one, two = (enc.cache.path(ns, image_key(i)) for i in IMAGES[:2])
        other_frame = one.read_bytes()
        raw = bytearray(other_frame)
        at = raw.find(enc.pooled(IMAGES)[0].float().numpy().tobytes())  # the stored features, in any layout
        assert at > 0
        raw[at] ^= 1  # one bit of one feature value
        one.write_bytes(bytes(raw))
        two.write_bytes(other_frame)  # another frame's entry in this frame's place
        again = enc(IMAGES)
        assert enc.cache.misses == IMAGES.shape[0] + 2  # both entries computed again
        torch.testing.assert_close(again, first, rtol=1e-4, atol=1e-5)
        np.savez(two, features=np.zeros((1, 2)), check=np.array("nonsense"))  # another shape, a foreign check
        torch.testing.assert_close(enc(IMAGES), first, rtol=1e-4, atol=1e-5)
        assert enc.cache.misses == IMAGES.shape[0] + 3
