"""The closed loop's route (dial_trl/reproduce/closed_loop/navigation.py) on reference tracks written by hand: the
match moves forward only, the command reads the reference ahead, progress is arc length plus the along-track
offset."""

import numpy as np
import pytest

from dial_trl.benchmark.simulate import SIM_HZ
from dial_trl.intents import Route
from dial_trl.reproduce.closed_loop.navigation import SEARCH_WINDOW_S, ReferenceRoute


def _track(headings: np.ndarray, speed: float = 10.0) -> np.ndarray:
    """A track at ``speed`` following ``headings`` step by step (x, y, heading)."""
    step = speed / SIM_HZ
    xy = np.cumsum(np.stack([np.cos(headings), np.sin(headings)], 1) * step, axis=0)
    return np.column_stack([xy, headings])


def test_progress_is_arc_length_plus_the_along_track_offset():
    ref = ReferenceRoute(_track(np.zeros(400)), start=0)  # straight along +x, 0.5 m per step
    assert ref.locate([25.2, 0.3]) == 49  # nearest point: x = 0.5 · 50 = 25.0 at step 49
    assert ref.progress([25.2, 0.3]) == pytest.approx(24.5 + 0.2)  # s at step 49 is 24.5 m; +0.2 m along x
    assert ref.route_command() == Route.GO_STRAIGHT


def test_the_match_never_jumps_back_nor_further_than_its_window():
    ref = ReferenceRoute(_track(np.zeros(400)), start=100)
    assert ref.locate([0.0, 0.0]) == 100  # a point behind: the match stays
    window = int(SEARCH_WINDOW_S * SIM_HZ)
    assert ref.locate([190.0, 0.0]) == 100 + window  # far ahead: one window at a time


def test_the_command_turns_with_the_reference_ahead():
    """Straight for 5 s, then a 90° left turn within 2 s: from the start the next 8 s turn by +90° (left)."""
    headings = np.concatenate([np.zeros(100), np.linspace(0, np.pi / 2, 40), np.full(200, np.pi / 2)])
    ref = ReferenceRoute(_track(headings), start=0)
    assert ref.route_command() == Route.GO_LEFT
    with pytest.raises(ValueError, match="need an ego track"):
        ReferenceRoute(np.zeros((5, 2)), 0)
