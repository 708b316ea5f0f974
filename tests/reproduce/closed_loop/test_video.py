"""Episode videos (dial_trl/reproduce/closed_loop/video.py): frames written as a GIF (and an MP4) read back with
their count, size, colour and frame rate; nothing left at the path when there is nothing to write."""

import numpy as np
import pytest

from dial_trl.reproduce.closed_loop.video import VIDEO_FPS, write_video


def _frames(n: int) -> list:
    out = []
    for k in range(n):
        f = np.zeros((40, 60, 3), dtype=np.uint8)
        f[:, : 10 * (k + 1)] = (255, 0, 0)  # a red bar that grows frame by frame
        out.append(f)
    return out


def test_a_gif_holds_every_frame_at_the_video_rate(tmp_path):
    from PIL import Image

    path = write_video([None, *_frames(3), None], tmp_path / "v" / "ep.gif")  # None: steps between frames
    img = Image.open(path)
    assert img.n_frames == 3 and img.size == (60, 40) and img.info["duration"] == 1000 // VIDEO_FPS
    img.seek(2)
    rgb = np.asarray(img.convert("RGB"))
    assert tuple(rgb[0, 25]) == (255, 0, 0) and tuple(rgb[0, 45]) == (0, 0, 0)  # the third frame's 30 px bar
    assert sorted(p.name for p in path.parent.iterdir()) == ["ep.gif"]  # its temporary renamed away


def test_an_mp4_is_written_too(tmp_path):
    av = pytest.importorskip("av")
    path = write_video(_frames(4), tmp_path / "ep.mp4")
    with av.open(str(path)) as c:
        frames = list(c.decode(video=0))
    assert len(frames) == 4 and (frames[0].width, frames[0].height) == (60, 40)


def test_nothing_to_write_is_refused(tmp_path):
    with pytest.raises(ValueError, match="no frames"):
        write_video([None, None], tmp_path / "ep.gif")
    assert not (tmp_path / "ep.gif").exists()
