"""Synthetic WOD-E2E records built with our proto subset: for tests, demos and checking a converter setup
without the real data (which cannot be downloaded here). The layout follows the real records: two calibrated
cameras with JPEG images, 16 past states at 4 Hz, 20 future positions, a routing intent and rater trajectories."""

from __future__ import annotations

import io
from collections.abc import Sequence

import numpy as np

from dial_trl.wod.proto import E2EDFrame

FUTURE_T = np.arange(1, 21) * 0.25


def jpeg(color: tuple[int, int, int], h: int = 24, w: int = 32) -> bytes:
    """A solid-colour JPEG image."""
    from PIL import Image

    buf = io.BytesIO()
    Image.new("RGB", (w, h), color).save(buf, format="JPEG")
    return buf.getvalue()


def straight(v: float, n: int = 20, y: float = 0.0) -> np.ndarray:
    """``n`` waypoints (4 Hz) of driving straight at ``v`` m/s with lateral offset ``y``."""
    t = np.arange(1, n + 1) * 0.25
    return np.stack([v * t, np.full(n, y)], 1)


def make_record(
    seq: str,
    idx: int,
    raters: Sequence[tuple[np.ndarray, float | None]] | None = None,
    speed: float = 8.0,
    with_future: bool = True,
    *,
    cameras: Sequence[int] = (1, 2),
) -> bytes:
    """One serialised ``E2EDFrame`` named ``<seq>-<idx:03d>``; ``raters`` = (trajectory [n, 2], score or None);
    ``cameras``: the camera ids (1 FRONT, 2 FRONT_LEFT, … 8 REAR_RIGHT) with a solid-colour image each."""
    rec = E2EDFrame()
    rec.frame.context.name = f"{seq}-{idx:03d}"
    rec.frame.timestamp_micros = 1_000_000 + 100_000 * idx
    for cam in cameras:
        color = {1: (200, 10, 10), 2: (10, 200, 10)}.get(cam, (10, 10, 25 * cam))
        cal = rec.frame.context.camera_calibrations.add(name=cam, width=32, height=24)
        cal.intrinsic.extend([100.0, 100.0, 16.0, 12.0, 0, 0, 0, 0, 0])
        cal.extrinsic.transform.extend(np.eye(4).reshape(-1).tolist())
        rec.frame.images.add(name=cam, image=jpeg(color))
    tp = np.arange(-15, 1) * 0.25
    rec.past_states.pos_x.extend((speed * tp).tolist())
    rec.past_states.pos_y.extend([0.0] * 16)
    rec.past_states.vel_x.extend([speed] * 16)
    rec.past_states.vel_y.extend([0.0] * 16)
    rec.past_states.accel_x.extend([0.0] * 16)
    rec.past_states.accel_y.extend([0.0] * 16)
    if with_future:
        rec.future_states.pos_x.extend((speed * FUTURE_T).tolist())
        rec.future_states.pos_y.extend((0.1 * FUTURE_T).tolist())
    rec.intent = 1
    for traj, score in raters or []:
        p = rec.preference_trajectories.add()
        p.pos_x.extend(traj[:, 0].tolist())
        p.pos_y.extend(traj[:, 1].tolist())
        if score is not None:
            p.preference_score = score
    return rec.SerializeToString()
