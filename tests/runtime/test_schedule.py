"""The learning-rate schedule (dial_trl/runtime/schedule.py), against its closed form by hand."""

import pytest

from dial_trl.runtime.schedule import warmup_cosine


def test_warmup_then_cosine_to_the_final_fraction():
    # 4 warm-up steps: 1/4, 2/4, 3/4, 4/4; then the cosine from 1 at step 4 to 0.1 at step 14 (halfway: 0.55)
    assert [warmup_cosine(s, 4, 14) for s in range(4)] == [0.25, 0.5, 0.75, 1.0]
    assert warmup_cosine(4, 4, 14) == pytest.approx(1.0)
    assert warmup_cosine(9, 4, 14) == pytest.approx(0.1 + 0.9 * 0.5)
    assert warmup_cosine(14, 4, 14) == pytest.approx(0.1)
    assert warmup_cosine(40, 4, 14) == pytest.approx(0.1)  # past the end: the final rate
    assert warmup_cosine(0, 0, 10, final_fraction=0.0) == pytest.approx(1.0)
