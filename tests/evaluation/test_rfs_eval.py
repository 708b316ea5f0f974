"""The deployment evaluation on a pool (dial_trl/evaluation/rfs_eval.py)."""

import pytest
import torch

from dial_trl import keys
from dial_trl.data import load_benchmark
from dial_trl.evaluation.rfs_eval import evaluate_on_pool
from dial_trl.policy.deployment import intent_logits
from dial_trl.policy.normalizer import Normalizer
from dial_trl.runtime.policy_io import make_policy

CFG = {"dim": 32, "encoder_depth": 1, "head_depth": 1, "heads": 2, "image_keys": [keys.BEV]}


def test_abstaining_classifier_metrics(smoke_benchmark):
    pool = load_benchmark(smoke_benchmark, (keys.BEV,)).pool.frames
    held = torch.arange(pool.batch_size[0]) % 3 == 0
    torch.manual_seed(0)
    policy = make_policy(CFG, Normalizer.identity())
    kw = {"num_steps": 3, "best_of": False}
    plain = evaluate_on_pool(policy, pool, held, **kw)
    assert "intent/abstained" not in plain
    top = intent_logits(policy, pool).softmax(-1).amax(-1)
    tau = float(top.median())
    gated = evaluate_on_pool(policy, pool, held, min_confidence=tau, **kw)
    assert gated["intent/abstained"] == float((top < tau).double().mean())
    assert gated["intent/accuracy"] == plain["intent/accuracy"]  # the classifier is scored on its argmax either way
    # abstaining everywhere is the unguided NULL decode: the ordinary-SFT path of the same model
    everywhere = evaluate_on_pool(policy, pool, held, min_confidence=1.0, **kw)
    null = evaluate_on_pool(policy, pool, held, unconditional=True, **kw)
    assert everywhere["intent/abstained"] == 1.0
    for k in ("rfs/held_out", "rfs/rl_train", "rfs/full"):
        assert abs(everywhere[k] - null[k]) < 1e-4, k


def test_adherence_tool_sweeps_the_abstaining_classifier(smoke_benchmark, tmp_path, capsys, load_tool):
    """tools/adherence.py --min_confidence: one RFS entry per threshold, equal to evaluate_on_pool's own."""
    import json

    from dial_trl.runtime.checkpoint import save_checkpoint
    from dial_trl.splits import pool_held_out

    torch.manual_seed(0)
    policy = make_policy(CFG, Normalizer.identity())
    ckpt = tmp_path / "last.pt"
    payload = {"kind": "sft", "model": policy.state_dict(), "model_config": CFG, "dataset": str(smoke_benchmark)}
    save_checkpoint(ckpt, payload)
    tool = load_tool("adherence")
    out = tmp_path / "out.json"
    tool.main(
        ["--checkpoints", str(ckpt), "--num_steps", "3", "--threads", "1", "--min_confidence", "0.2", "1.0"]
        + ["--json", str(out), "--cfg_slope", "0", "2"]
    )
    record = json.loads(out.read_text())[str(ckpt)]
    got = record["abstain"]
    assert sorted(got) == ["0.2", "1.0"]
    bench = load_benchmark(smoke_benchmark, (keys.BEV,))
    want = evaluate_on_pool(
        policy, bench.pool.frames, pool_held_out(bench), num_steps=3, min_confidence=0.2, best_of=False
    )
    assert got["0.2"] == pytest.approx(want, abs=1e-6)
    assert got["1.0"]["intent/abstained"] == 1.0
    printed = capsys.readouterr().out
    assert "abstain below p=0.2" in printed and "adaptive a=2" in printed
    # slope 0 is the fixed deployment weight; slope 2 is the library's adaptive adherence of the same frames
    fixed = record["adherence"]["1.5"]
    assert {k: record["adaptive"]["0.0"][k] for k in ("overall", "logged", "non_logged")} == {
        k: fixed[k] for k in ("overall", "logged", "non_logged")
    }
    from dial_trl.evaluation.adherence import intent_adherence

    frames = bench.pool.frames[pool_held_out(bench)]
    two = intent_adherence(policy, frames, cfg_weights=(1.5,), num_steps=3, cfg_slope=2.0)[1.5]
    assert record["adaptive"]["2.0"]["non_logged"] == pytest.approx(two.non_logged, nan_ok=True)
    assert record["adaptive"]["2.0"]["counts"] == two.counts


def test_a_grpo_checkpoint_finds_its_benchmark_through_its_sft_checkpoint(smoke_benchmark, tmp_path, load_tool):
    """GRPO checkpoints name their SFT checkpoint (and --init.dataset when set), not a dataset: tools/adherence.py
    used to fail on them with KeyError 'dataset'. The same weights give the same numbers as the SFT checkpoint."""
    import json

    from dial_trl.runtime.checkpoint import CheckpointError, save_checkpoint
    from dial_trl.runtime.datasets import checkpoint_dataset

    torch.manual_seed(0)
    policy = make_policy(CFG, Normalizer.identity())
    sft = tmp_path / "sft.pt"
    save_checkpoint(
        sft, {"kind": "sft", "model": policy.state_dict(), "model_config": CFG, "dataset": str(smoke_benchmark)}
    )
    grpo = tmp_path / "grpo.pt"
    grpo_payload = {"kind": "grpo", "model": policy.state_dict(), "model_config": CFG, "sft_checkpoint": str(sft)}
    save_checkpoint(grpo, {**grpo_payload, "config": {"init": {"dataset": ""}}})
    assert checkpoint_dataset({**grpo_payload, "config": {"init": {"dataset": "elsewhere"}}}) == "elsewhere"
    assert checkpoint_dataset(grpo_payload) == str(smoke_benchmark)
    with pytest.raises(CheckpointError, match="SFT checkpoint"):
        checkpoint_dataset({"kind": "grpo", "sft_checkpoint": str(tmp_path / "gone.pt")})
    tool = load_tool("adherence")
    out = tmp_path / "out.json"
    tool.main(["--checkpoints", str(sft), str(grpo), "--num_steps", "2", "--threads", "1", "--json", str(out)])
    record = json.loads(out.read_text())
    assert record[str(grpo)]["adherence"] == record[str(sft)]["adherence"]


def test_a_test_split_is_scored_apart_from_rl_train_and_held_out(smoke_benchmark):
    """With a test mask, rfs/test is the mean over those frames of the deployed decode's standard RFS (scored here
    by hand), rl_train covers only the frames in neither split, and overlapping masks are refused."""
    from dial_trl.policy.deployment import deploy
    from dial_trl.rewards.rfs import rater_feedback_score

    pool = load_benchmark(smoke_benchmark, (keys.BEV,)).pool.frames
    n = pool.batch_size[0]
    held, test = torch.arange(n) % 4 == 0, torch.arange(n) % 4 == 1
    torch.manual_seed(0)
    policy = make_policy(CFG, Normalizer.identity())
    out = evaluate_on_pool(policy, pool, held, num_steps=3, best_of=False, test=test)
    traj = deploy(policy, pool, num_steps=3).trajectory
    score = rater_feedback_score(
        traj, pool[keys.RATER_TRAJECTORIES], pool[keys.RATER_SCORES], pool[keys.INIT_SPEED].reshape(-1)
    ).score.double()
    assert out["rfs/test"] == pytest.approx(float(score[test].mean()), abs=1e-6)
    assert out["rfs/held_out"] == pytest.approx(float(score[held].mean()), abs=1e-6)
    assert out["rfs/rl_train"] == pytest.approx(float(score[~held & ~test].mean()), abs=1e-6)
    assert out["rfs/full"] == pytest.approx(float(score.mean()), abs=1e-6)
    without = evaluate_on_pool(policy, pool, held, num_steps=3, best_of=False)
    assert "rfs/test" not in without
    assert without["rfs/rl_train"] == pytest.approx(float(score[~held].mean()), abs=1e-6)
    with pytest.raises(ValueError, match="overlap"):
        evaluate_on_pool(policy, pool, held, num_steps=3, best_of=False, test=held)
