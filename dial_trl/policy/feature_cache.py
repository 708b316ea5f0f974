"""A disk cache of a frozen image backbone's features, so that each camera frame is encoded once.

With a frozen backbone (``ImageEncoderSpec(mode="frozen")``) the pooled feature map of an image is a fixed function
of its bytes: the SFT epochs, every GRPO rollout and replay (under θ and under the frozen reference) and every
evaluation decode of the same frame would recompute it. :class:`FrozenFeatureCache` stores it once per frame under

    <root>/<namespace>/<ab>/<image hash>.npz

where ``namespace`` is a hash of the backbone's weights and of everything else that shapes the features (its class,
its backend and config overrides such as the activation or a layer-norm epsilon, input normalisation, resize, token
grid), and the image hash is a BLAKE2b digest of the image tensor's bytes, dtype and shape. A cached feature is
therefore reused only for the same pixels through the same frozen network; new weights (another checkpoint, another
weights file) or another config get a new namespace. Each entry holds the features and a check: its namespace,
its image hash and a SHA-256 of the feature bytes, shape and dtype. An entry whose check fails (a flipped byte,
another frame's entry copied over it, a file of another shape) or that cannot be read is computed again and
rewritten. Features are computed in float32 with autocast off, so a bf16 run and an fp32 run share them. Files are
written to a temporary name and renamed, so an interrupted write leaves no partial entry.

Not in DIAL (the paper does not say how its VLA's encoder is run); the projection to the flow head's width and the
token positions stay trainable and are applied after the cache.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
import zipfile
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np
import torch


def _bytes(t: torch.Tensor) -> bytes:
    flat = t.detach().cpu().contiguous().reshape(-1)
    if flat.dtype == torch.bfloat16:  # numpy has no bfloat16: the same bits as int16
        flat = flat.view(torch.int16)
    return flat.numpy().tobytes()


def image_key(image: torch.Tensor) -> str:
    """The BLAKE2b digest (32 hex digits) of one image tensor's bytes, dtype and shape."""
    h = hashlib.blake2b(digest_size=16)
    h.update(f"{image.dtype}{tuple(image.shape)}".encode())
    h.update(_bytes(image))
    return h.hexdigest()


def weights_key(tensors: Iterable[tuple[str, torch.Tensor]], *extra: object) -> str:
    """A SHA-256 digest (16 hex digits) of named tensors (a backbone's parameters and buffers) and ``extra``
    settings (their ``repr``)."""
    h = hashlib.sha256()
    for name, t in tensors:
        h.update(f"{name}:{t.dtype}:{tuple(t.shape)}".encode())
        h.update(_bytes(t))
    for e in extra:
        h.update(repr(e).encode())
    return h.hexdigest()[:16]


class FrozenFeatureCache:
    """Per-image features of a frozen backbone on disk (module doc).

    Args:
        root: the cache directory (created on first write).

    ``hits`` and ``misses`` count the images served from disk and computed since construction.
    """

    def __init__(self, root: str | Path):
        self.root = Path(root).expanduser()
        self.hits = 0
        self.misses = 0

    def path(self, namespace: str, key: str) -> Path:
        return self.root / namespace / key[:2] / f"{key}.npz"

    @staticmethod
    def check(namespace: str, key: str, value: np.ndarray) -> str:
        """What an entry must carry to be served: its place and a digest of its content."""
        digest = hashlib.sha256(f"{value.dtype}{value.shape}".encode() + np.ascontiguousarray(value).tobytes())
        return f"{namespace}/{key}:{digest.hexdigest()}"

    def _read(self, namespace: str, key: str) -> np.ndarray | None:
        try:
            with np.load(self.path(namespace, key), allow_pickle=False) as entry:
                value, check = entry["features"], str(entry["check"])
        except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile):  # absent, or not an entry: again
            return None
        return value if check == self.check(namespace, key, value) else None  # damaged or misplaced: again

    def _write(self, namespace: str, key: str, value: np.ndarray) -> None:
        path = self.path(namespace, key)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as f:
                np.savez(f, features=value, check=np.array(self.check(namespace, key, value)))
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise

    def features(
        self, images: torch.Tensor, compute: Callable[[torch.Tensor], torch.Tensor], namespace: str
    ) -> torch.Tensor:
        """``compute(images)`` [B, ...] (float32), served from the cache where an image of the batch is there;
        the missing images are computed in one batch and stored."""
        keys = [image_key(img) for img in images]
        known: dict[str, np.ndarray | None] = {k: None for k in keys}  # one read per distinct image
        for k in known:
            known[k] = self._read(namespace, k)
        first = {k: i for i, k in reversed(list(enumerate(keys)))}  # each image's first row in the batch
        todo = {k: first[k] for k, v in known.items() if v is None}
        if todo:
            with torch.no_grad(), torch.autocast(images.device.type, enabled=False):
                fresh = compute(images[list(todo.values())]).float().cpu().numpy()
            for j, k in enumerate(todo):
                known[k] = fresh[j]
                self._write(namespace, k, fresh[j])
        self.misses += len(todo)
        self.hits += len(keys) - len(todo)
        return torch.from_numpy(np.stack([known[k] for k in keys])).to(images.device)
