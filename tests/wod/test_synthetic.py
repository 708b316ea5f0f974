"""Synthetic WOD-E2E records (dial_trl/wod/synthetic.py): a record parses back, with our proto, into the frame it
was asked for, field by field against values written out here."""

import io

import numpy as np
import pytest

from dial_trl.wod.proto import E2EDFrame
from dial_trl.wod.synthetic import jpeg, make_record, straight


def test_straight_is_constant_speed_at_4_hz():
    traj = straight(8.0, n=4, y=1.5)
    assert traj.tolist() == [[2.0, 1.5], [4.0, 1.5], [6.0, 1.5], [8.0, 1.5]]


def test_a_record_parses_back_into_what_was_asked_for():
    raters = [(straight(6.0), 9.0), (straight(6.0, n=12, y=3.5), None)]
    rec = E2EDFrame.FromString(make_record("seqA", 3, raters, speed=10.0, cameras=(1, 4)))
    assert rec.frame.context.name == "seqA-003" and rec.frame.timestamp_micros == 1_300_000
    assert [c.name for c in rec.frame.context.camera_calibrations] == [1, 4]
    assert list(rec.past_states.pos_x)[-3:] == [-5.0, -2.5, 0.0] and len(rec.past_states.pos_x) == 16
    assert set(rec.past_states.vel_x) == {10.0} and set(rec.past_states.pos_y) == {0.0}
    assert list(rec.future_states.pos_x)[:2] == [2.5, 5.0] and len(rec.future_states.pos_x) == 20
    assert list(rec.future_states.pos_y)[0] == pytest.approx(0.025)  # 0.1 m/s lateral drift
    assert rec.intent == 1
    first, second = rec.preference_trajectories
    assert first.preference_score == 9.0 and list(first.pos_x)[:2] == [1.5, 3.0]
    assert not second.HasField("preference_score") and len(second.pos_x) == 12 and set(second.pos_y) == {3.5}
    assert not E2EDFrame.FromString(make_record("s", 0, with_future=False)).future_states.pos_x


def test_camera_images_are_jpegs_of_their_colour():
    from PIL import Image

    img = Image.open(io.BytesIO(jpeg((200, 10, 10), h=8, w=12)))
    assert img.format == "JPEG" and img.size == (12, 8)
    assert np.abs(np.asarray(img, dtype=float).mean(axis=(0, 1)) - [200, 10, 10]).max() < 8  # JPEG rounding
