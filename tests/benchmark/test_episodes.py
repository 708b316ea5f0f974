"""Sequences of the embedded benchmark (dial_trl/benchmark/episodes.py): the same sequence for the same seed, a
training sequence's frames every 0.5 s with the labeller's intent, and a pool sequence's one rated frame."""

import numpy as np
import torch

from dial_trl import keys
from dial_trl.benchmark.episodes import SequenceTask, make_sequence
from dial_trl.intents import label_intents


def test_sequences_are_deterministic_for_their_seed():
    task = SequenceTask("ix-t00000", "intersection", 123, labelled=True)
    a, b = make_sequence(task), make_sequence(task)
    for k in a.frames[0]:
        np.testing.assert_array_equal(a.frames[0][k], b.frames[0][k])
    assert a.raters == b.raters


def test_a_training_sequence_is_cut_every_half_second_with_the_labellers_intent():
    seq = make_sequence(SequenceTask("mg-t00000", "merge", 321, labelled=False))
    assert len(seq.frames) >= 10 and not seq.raters
    assert np.allclose(np.diff(seq.frame_times_s), 0.5)
    assert seq.frame_times_s[0] >= 4.0  # 4 s of past before the first frame
    for f in seq.frames:
        action = torch.as_tensor(f[keys.ACTION][None], dtype=torch.float32)
        speed = torch.as_tensor(f[keys.INIT_SPEED], dtype=torch.float32)
        assert int(f[keys.INTENT][0]) == int(label_intents(action, speed)[0])


def test_a_pool_sequence_has_one_frame_and_three_raters():
    seq = make_sequence(SequenceTask("mg-p00000", "merge", 654, labelled=True))
    assert len(seq.frames) == 1 and len(seq.raters) == 3
    frame = seq.frames[0]
    assert frame[keys.RATER_TRAJECTORIES].shape == (3, 20, 2) and frame[keys.RATER_SCORES].shape == (3,)
    assert ((frame[keys.RATER_SCORES] >= 0) & (frame[keys.RATER_SCORES] <= 10)).all()
