"""The dataset card (dial_trl/benchmark/card.py): a build's README states what its benchmark.json measured, in
LeRobot's front-matter form, in the root and in each dataset folder."""

import json

from dial_trl.data import META_FILE


def test_the_card_states_the_builds_own_figures(smoke_benchmark):
    meta = json.loads((smoke_benchmark / META_FILE).read_text())
    props = meta["properties"]
    card = (smoke_benchmark / "README.md").read_text()
    assert card.startswith("---\n")  # the Hub's YAML front matter
    for text in (
        f"content hash\n`{meta['content_hash']}`",
        f"`train/`: {props['num_train_frames']} frames from {props['num_train_sequences']} sequences",
        f"`rfs_pool/`: {props['num_pool_frames']} rater-labelled frames",
        f"| standard RFS of the logged future (pool) | {props['logged_rfs']:.3f} |",
        f"| pool frames whose raters span >= 2 intents | {100 * props['rater_intent_span_2plus']:.1f}% |",
        f"Training intent histogram: {props['train_intent_histogram']}",
    ):
        assert text in card, text
    for sub in ("train", "rfs_pool"):
        assert (smoke_benchmark / sub / "README.md").read_text().split("---\n", 2)[2] == card.split("---\n", 2)[2]
