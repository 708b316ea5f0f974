"""The route of a closed-loop episode: the demonstrator's own path through the same episode.

The dataset's routing command comes from where the logged driver went next (:func:`dial_trl.benchmark.frames.
route_command`). In the loop the ego's future is not logged, so the navigator follows a *reference*: the
demonstrator's path when the same (scenario, seed) is simulated without intervention, which is exactly the logged
episode a dataset frame would have been cut from. At every step the ego is located on the reference (the nearest
reference point in a forward window from the previous match, so the match never jumps back along a looping route);
the command is the 45° heading rule on the reference from there to 8 s ahead, and progress is the reference arc
length at the match plus the along-track offset from it (m along the route).
"""

from __future__ import annotations

import numpy as np

from dial_trl.benchmark.frames import ROUTE_LOOKAHEAD_S, route_command_from_headings
from dial_trl.benchmark.simulate import SIM_HZ

SEARCH_WINDOW_S = 6.0  # how far ahead along the reference (in demonstrator time) a match may move per call


class ReferenceRoute:
    """Navigator and progress yardstick along a reference ego track ``ego`` [N, 6] (x, y, heading, …)."""

    def __init__(self, ego: np.ndarray, start: int):
        ego = np.asarray(ego, dtype=float)
        if ego.ndim != 2 or ego.shape[1] < 3 or not 0 <= start < len(ego):
            raise ValueError(f"need an ego track [N, >=3] and a start step in it, got {ego.shape} and {start}")
        self.xy = ego[:, :2]
        self.heading = ego[:, 2]
        self.s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(self.xy, axis=0), axis=1))])
        self.index = start
        self.window = int(SEARCH_WINDOW_S * SIM_HZ)

    def locate(self, xy: np.ndarray) -> int:
        """Advance the match to the reference step nearest ``xy`` within the forward window; returns it."""
        lo, hi = self.index, min(self.index + self.window, len(self.xy) - 1)
        d2 = np.sum((self.xy[lo : hi + 1] - np.asarray(xy, float)) ** 2, axis=1)
        self.index = lo + int(np.argmin(d2))
        return self.index

    def route_command(self) -> int:
        """The routing command at the current match (the dataset's rule on the reference's next 8 s)."""
        end = min(self.index + int(ROUTE_LOOKAHEAD_S * SIM_HZ), len(self.xy) - 1)
        return route_command_from_headings(self.heading[self.index : end + 1])

    def progress(self, xy: np.ndarray) -> float:
        """Metres along the route of ``xy`` at the current match: arc length plus the along-track offset."""
        h = self.heading[self.index]
        d = np.asarray(xy, float) - self.xy[self.index]
        return float(self.s[self.index] + d[0] * np.cos(h) + d[1] * np.sin(h))
