"""The closed-loop episode runner (dial_trl/reproduce/closed_loop/runner.py): episodes reproducible with or without
video, a policy that raises reported while the rest continue, bad plans refused, braking bounded by hand, evaluation
seeds apart from the build's."""

import math

import numpy as np
import pytest

from dial_trl.benchmark.build import PRESETS, make_tasks
from dial_trl.benchmark.scenarios import SCENARIOS
from dial_trl.reproduce.closed_loop import (
    EVAL_SEED_BASE,
    ConstantVelocity,
    Demonstrator,
    EpisodeSpec,
    Plan,
    PolicySpec,
    StandStill,
    aggregate,
    closed_loop_episodes,
    iter_episodes,
    run_episode,
)
from dial_trl.reproduce.closed_loop.runner import HANDOVER_S


@pytest.mark.slow
def test_stand_still_makes_no_progress_beyond_braking():
    """Stand-still brakes to a halt: it travels its braking distance and no more; the demonstrator drives on."""
    spec = EpisodeSpec("highway", EVAL_SEED_BASE + 3)
    still = run_episode(StandStill(), spec, rate_plans_every=0)
    demo = run_episode(Demonstrator(), spec, rate_plans_every=0)
    from dial_trl.benchmark.simulate import simulate_episode

    v0 = simulate_episode(SCENARIOS["highway"], spec.seed).ego[int(HANDOVER_S * 20), 3]

    # highway-env moves with the speed before the step's acceleration. The hardest stop (a = -8 throughout) is the
    # lower bound; the controller's proportional term alone (a = max(-8, -1.5 v); its integral only brakes harder)
    # the upper one.
    def braking(rule):
        v, d = v0, 0.0
        for _ in range(400):
            d, v = d + v * 0.05, max(v + rule(v) * 0.05, 0.0)
        return d

    hardest, proportional = braking(lambda v: -8.0), braking(lambda v: max(-8.0, -1.5 * v))
    assert hardest - 1e-6 <= still["distance_m"] <= proportional + 1e-6
    assert still["progress_m"] <= still["distance_m"] + 0.5  # along the route: no more than it drove
    assert demo["progress_m"] > 10 * still["progress_m"]
    assert demo["route_completion"] == pytest.approx(1.0)


@pytest.mark.slow
def test_constant_velocity_collides_more_than_the_demonstrator_at_intersections():
    """Crossing traffic: constant velocity ignores it; the demonstrator yields. Reported rates, by construction."""
    eps = [EpisodeSpec("intersection", EVAL_SEED_BASE + i) for i in range(6)]
    cv = aggregate(list(iter_episodes(ConstantVelocity(), eps, rate_plans_every=0)))
    demo = aggregate(list(iter_episodes(Demonstrator(), eps, rate_plans_every=0)))
    assert cv["collision"]["mean"] > demo["collision"]["mean"]
    assert demo["collision"]["mean"] <= 1 / 6


def test_episode_is_reproducible_and_video_does_not_change_it(tmp_path):
    spec = EpisodeSpec("merge", EVAL_SEED_BASE + 5)
    a = run_episode(ConstantVelocity(), spec)
    b = run_episode(ConstantVelocity(), spec, video_path=tmp_path / "m.gif")
    assert (tmp_path / "m.gif").stat().st_size > 1000
    b.pop("video")
    assert a.keys() == b.keys()
    for k in a:
        assert a[k] == b[k] or (isinstance(a[k], float) and math.isnan(a[k]) and math.isnan(b[k])), k


class Raises(ConstantVelocity):
    name = "raises"

    def __init__(self, at_plan):
        self.at_plan, self.calls = at_plan, 0

    def plan(self, observation):
        self.calls += 1
        if self.calls == self.at_plan:
            raise RuntimeError("boom")
        return super().plan(observation)


def test_a_raising_policy_is_reported_and_the_rest_continue():
    eps = [EpisodeSpec("merge", EVAL_SEED_BASE), EpisodeSpec("merge", EVAL_SEED_BASE + 1)]
    out = list(iter_episodes(Raises(at_plan=3), eps, rate_plans_every=0))
    assert "error" in out[0] and "boom" in out[0]["error"]
    assert "step 100" in out[0]["error"] and f"seed {EVAL_SEED_BASE}" in out[0]["error"]  # third plan: 4 s + 1 s
    assert "error" not in out[1] and out[1]["plans"] > 3


def test_bad_plans_and_specs_are_refused():
    class Wrong(ConstantVelocity):
        def plan(self, observation):
            return Plan(np.zeros((10, 2)))

    out = list(iter_episodes(Wrong(), [EpisodeSpec("merge", EVAL_SEED_BASE)], rate_plans_every=0))
    assert "shape (10, 2)" in out[0]["error"]
    with pytest.raises(ValueError, match="no intents"):
        PolicySpec("stand_still", intent=2)
    with pytest.raises(ValueError, match="checkpoint path"):
        PolicySpec("checkpoint")
    with pytest.raises(ValueError, match="unknown scenario"):
        closed_loop_episodes(2, ["motorway"])


def test_evaluation_seeds_are_never_build_seeds():
    used = set()
    for name in ("default", "default-cf", "smoke"):
        train, pool = make_tasks(PRESETS[name])
        used |= {t.seed for t in train + pool}
    eps = closed_loop_episodes(200)
    assert len({e.seed for e in eps}) == len(eps) and not used & {e.seed for e in eps}
