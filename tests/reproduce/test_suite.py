"""The report's evaluation suite (dial_trl/reproduce/suite.py) on two tiny SFT models: what it writes, the logged
trajectory's RFS on the held-out split, and a second call that reads every evaluation back from the cache."""

import pytest


@pytest.mark.slow  # two smoke SFT runs and their evaluations
def test_the_suite_evaluates_once_and_reads_back_from_the_cache(tmp_path, smoke_benchmark, smoke_sft_pair):
    from dial_trl import keys
    from dial_trl.data import load_benchmark
    from dial_trl.reproduce.cache import EvalCache
    from dial_trl.reproduce.suite import evaluate_checkpoints
    from dial_trl.rewards.rfs import rater_feedback_score
    from dial_trl.splits import pool_held_out

    intent, ordinary = smoke_sft_pair

    def suite(cache: EvalCache, out):
        out.mkdir()
        return evaluate_checkpoints(
            sft_ckpt=intent,
            uncond_ckpt=ordinary,
            variants={},
            best_of_k_samples=16,
            num_steps=2,
            gallery_frames=1,
            cache=cache,
            out=out,
        )

    cache = EvalCache(tmp_path / "cache")
    first = suite(cache, tmp_path / "a")
    computed = cache.computed
    assert computed > 0 and first.ks == [1, 2, 4, 8, 16]
    assert set(first.per_scene) == {"uncond", "gt", "predicted", "top_rater", "random", "pooled"}
    bench = load_benchmark(smoke_benchmark)
    held = bench.pool.frames[pool_held_out(bench)]
    logged = rater_feedback_score(
        held[keys.ACTION], held[keys.RATER_TRAJECTORIES], held[keys.RATER_SCORES], held[keys.INIT_SPEED].reshape(-1)
    ).score.double()
    assert first.logged_scenes.tolist() == logged.tolist()
    for name in ("best_of_k.json", "best_of_k.png", "gallery_sft.png"):
        assert (tmp_path / "a" / name).stat().st_size > 0, name
    again = EvalCache(tmp_path / "cache")
    second = suite(again, tmp_path / "b")
    assert again.computed == 0  # every evaluation read back
    assert {k: v for k, v in second.timings.items() if k.startswith("eval-")} == {
        "eval-best-of-k": "cached",
        "eval-diversity": "cached",
        "eval-adherence": "cached",
    }
    for curve, by_k in first.per_scene.items():
        for k, v in by_k.items():
            assert (v is None and second.per_scene[curve][k] is None) or v.equal(second.per_scene[curve][k])
