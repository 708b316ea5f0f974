"""Pictures of closed-loop episodes: highway-env's own offscreen renderer, the current plan drawn on top.

Frames are taken every other simulation step (10 frames per second of simulated time) and written as an animated
GIF (plays inline in Markdown and on GitHub) or an MP4 (PyAV, which LeRobot already installs).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from dial_trl.benchmark.simulate import SIM_HZ, Simulation

VIDEO_FPS = 10
MAX_SIDE_PX = 400  # larger renders are halved (GIF encoding time grows with the pixel count)
PLAN_COLOUR = (230, 40, 160)


def render_frame(sim: Simulation, plan_world: np.ndarray | None) -> np.ndarray | None:
    """RGB frame [H, W, 3] uint8 of ``sim`` now (every other step; ``None`` in between) with ``plan_world``
    [20, 2] (the log's world frame) drawn as a polyline with dots."""
    if sim.step % (SIM_HZ // VIDEO_FPS):
        return None
    from PIL import Image, ImageDraw

    img = sim.env.render()
    if img is None:
        raise RuntimeError("highway-env returned no frame: the simulation was not created with render=True")
    pil = Image.fromarray(np.ascontiguousarray(img))
    if plan_world is not None:
        surface = sim.env.viewer.sim_surface
        pix = [surface.pos2pix(float(x), -float(y)) for x, y in plan_world]  # the log's y is highway-env's −y
        draw = ImageDraw.Draw(pil)
        draw.line(pix, fill=PLAN_COLOUR, width=3)
        for px, py in pix[3::4]:
            draw.ellipse([px - 3, py - 3, px + 3, py + 3], fill=PLAN_COLOUR)
    if max(pil.size) > MAX_SIDE_PX:
        pil = pil.resize((pil.width // 2, pil.height // 2), Image.Resampling.BILINEAR)
    return np.asarray(pil)


def write_video(frames: Sequence[np.ndarray | None], path: str | Path) -> Path:
    """Write the non-``None`` ``frames`` to ``path`` (.gif or .mp4) at :data:`VIDEO_FPS`."""
    path = Path(path)
    frames = [f for f in frames if f is not None]
    if not frames:
        raise ValueError("no frames to write")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp" + path.suffix)
    if path.suffix == ".gif":
        from PIL import Image

        images = [Image.fromarray(f) for f in frames]
        images[0].save(tmp, save_all=True, append_images=images[1:], duration=1000 // VIDEO_FPS, loop=0)
    elif path.suffix == ".mp4":
        import av

        h, w = (d - d % 2 for d in frames[0].shape[:2])  # yuv420p needs even sizes
        with av.open(str(tmp), mode="w") as out:
            stream = out.add_stream("libx264" if "libx264" in av.codecs_available else "mpeg4", rate=VIDEO_FPS)
            stream.width, stream.height, stream.pix_fmt = w, h, "yuv420p"
            for f in frames:
                for packet in stream.encode(
                    av.VideoFrame.from_ndarray(np.ascontiguousarray(f[:h, :w]), format="rgb24")
                ):
                    out.mux(packet)
            for packet in stream.encode():
                out.mux(packet)
    else:
        raise ValueError(f"video format {path.suffix!r}: use .gif or .mp4")
    tmp.replace(path)
    return path
