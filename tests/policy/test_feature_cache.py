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
        files = sorted((tmp_path / "cache").rglob("*.npy"))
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
