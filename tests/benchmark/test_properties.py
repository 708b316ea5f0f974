"""The measured properties of a build (dial_trl/benchmark/properties.py) on the smoke benchmark, recounted here
from the datasets' frames: sizes, the pool split, rater scores by rank, the intent histogram, and the rates'
ranges."""

import numpy as np

from dial_trl import keys
from dial_trl.benchmark.properties import measure_properties
from dial_trl.data import load_frames
from dial_trl.intents import INTENT_NAMES
from dial_trl.splits import held_out_count


def test_properties_recounted_from_the_frames(smoke_benchmark):
    props = measure_properties(smoke_benchmark)
    train = load_frames(smoke_benchmark / "train", image_keys=())
    pool = load_frames(smoke_benchmark / "rfs_pool", image_keys=())
    n = pool.frames.batch_size[0]
    assert props["num_train_frames"] == train.frames.batch_size[0] and props["num_pool_frames"] == n
    assert props["num_train_sequences"] == len(set(train.sequence_ids))
    assert props["pool_split"] == {"rl_train": n - held_out_count(n), "held_out": held_out_count(n)}
    scores = np.sort(pool.frames[keys.RATER_SCORES].numpy(), axis=1)[:, ::-1]
    assert props["rater_score_mean_by_rank"] == [round(float(x), 3) for x in scores.mean(0)]
    counts = np.bincount(train.frames[keys.INTENT].reshape(-1).numpy(), minlength=len(INTENT_NAMES))
    hist = props["train_intent_histogram"]
    assert set(hist) <= set(INTENT_NAMES) and abs(sum(hist.values()) - 1.0) < 1e-3
    for i, name in enumerate(INTENT_NAMES):
        assert hist.get(name, 0.0) == round(counts[i] / counts.sum(), 4), name
    for rate in ("rater_intent_span_2plus", "top_rater_intent_differs", "another_maneuver_preferred"):
        assert 0.0 <= props[rate] <= 1.0
    assert sum(props["pool_scenarios"].values()) == n
