"""The closed loop's policies (dial_trl/reproduce/closed_loop/policies.py): the reference planners by hand, and
policy specs that refuse what does not make a policy."""

import numpy as np
import pytest

from dial_trl import keys
from dial_trl.reproduce.closed_loop.policies import (
    ConstantVelocity,
    Demonstrator,
    LogReplay,
    PolicySpec,
    StandStill,
)


def _obs(vx: float, vy: float) -> dict:
    state = np.zeros((16, 6), dtype=np.float32)
    state[-1, 2:4] = (vx, vy)
    return {keys.STATE: state}


def test_constant_velocity_keeps_the_velocity_vector_for_5_s():
    plan = ConstantVelocity().plan(_obs(8.0, -1.0))
    t = np.arange(1, 21) * 0.25
    assert plan.trajectory.shape == (20, 2) and plan.intent is None
    assert np.allclose(plan.trajectory, np.stack([8.0 * t, -1.0 * t], 1))


def test_stand_still_and_the_demonstrator():
    assert not StandStill().plan(_obs(5.0, 0.0)).trajectory.any() and not StandStill.drives_itself
    assert Demonstrator().plan(_obs(5.0, 0.0)) is None and Demonstrator.drives_itself


def test_log_replay_plans_the_reference_future_it_was_given():
    replay = LogReplay()
    with pytest.raises(RuntimeError, match="reference future"):
        replay.plan(_obs(0.0, 0.0))
    future = np.arange(40, dtype=float).reshape(20, 2)
    replay.set_reference_future(future)
    assert np.array_equal(replay.plan(_obs(0.0, 0.0)).trajectory, future.astype(np.float32))


def test_specs_build_their_policy_and_refuse_what_is_not_one():
    assert isinstance(PolicySpec("constant_velocity").build(), ConstantVelocity)
    assert PolicySpec("stand_still").label == "stand_still"
    assert PolicySpec("checkpoint", checkpoint="runs/x/last.pt").label == "runs/x/last.pt"
    for kwargs, match in (
        ({"kind": "autopilot"}, "unknown policy"),
        ({"kind": "checkpoint"}, "needs a checkpoint path"),
        ({"kind": "stand_still", "checkpoint": "x.pt"}, "only it takes one"),
        ({"kind": "stand_still", "intent": 2}, "needs an intent-conditioned checkpoint"),
    ):
        with pytest.raises(ValueError, match=match):
            PolicySpec(**kwargs)
