"""The GRPO recipe end to end: runs, resumes and refuses as documented."""

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from dial_trl.collectors.multi_intent import assign_intents
from dial_trl.runtime.checkpoint import load_checkpoint
from dial_trl.runtime.metric_log import read_metrics

from .test_sft import smoke_sft_argv

ROOT = Path(__file__).resolve().parents[2]


# ---------------------------------------------------------------- the recipe


@pytest.fixture(scope="module")
def sft_checkpoint(smoke_benchmark, tmp_path_factory, load_recipe):
    run = tmp_path_factory.mktemp("sft") / "run"
    sft = load_recipe("sft")
    old = signal.getsignal(signal.SIGINT)
    path = sft.main(
        [
            *smoke_sft_argv(smoke_benchmark, run),
            "--optim.steps",
            "10",
            "--eval.every",
            "100",
        ]
    )
    signal.signal(signal.SIGINT, old)
    return path


@pytest.mark.slow
def test_smoke_recipe_runs_end_to_end_as_a_subprocess(tmp_path, sft_checkpoint):
    run = tmp_path / "grpo"
    done = subprocess.run(
        [
            sys.executable,
            "recipes/grpo_multi_intent.py",
            "--preset",
            "smoke",
            "--init.sft_checkpoint",
            str(sft_checkpoint),
            "--run.dir",
            str(run),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        env={**os.environ, "WANDB_MODE": "offline"},
        timeout=300,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    assert "replay check passed" in done.stdout + done.stderr
    rows = read_metrics(run)
    assert [r["step"] for r in rows if "eval/rfs/held_out" in r] == [0, 2, 4]
    train = [r for r in rows if "losses/loss_objective" in r]
    assert len(train) == 4 and all(r["time/update_s"] > 0 for r in train)
    assert (run / "checkpoints" / "best.pt").exists() and list((run / "wandb").glob("offline-run-*"))
    # the smoke run learns: graded rewards give non-zero advantages, and the weights move away from the SFT ones
    assert all(r["train/zero_spread_fraction"] < 1.0 and r["train/advantage_abs_mean"] > 0.1 for r in train)
    sft_w, grpo_w = load_checkpoint(sft_checkpoint)["model"], load_checkpoint(run / "checkpoints" / "last.pt")["model"]
    moved = max(float((grpo_w[k].float() - sft_w[k].float()).abs().max()) for k in sft_w)
    assert moved > 1e-5


def test_missing_sft_checkpoint_is_a_clear_error(tmp_path):
    done = subprocess.run(
        [
            sys.executable,
            "recipes/grpo_multi_intent.py",
            "--init.sft_checkpoint",
            str(tmp_path / "none.pt"),
            "--run.dir",
            str(tmp_path / "r"),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode != 0 and "recipes/sft.py" in done.stderr


def test_resume_is_exact(tmp_path, sft_checkpoint, load_recipe):
    grpo = load_recipe("grpo_multi_intent")
    common = [
        "--preset",
        "smoke",
        "--init.sft_checkpoint",
        str(sft_checkpoint),
        "--run.wandb",
        "false",
        "--optim.iterations",
        "4",
        "--eval.every",
        "100",
    ]
    old = signal.getsignal(signal.SIGINT)
    grpo.main([*common, "--run.dir", str(tmp_path / "full"), "--run.checkpoint_every", "4"])
    split = tmp_path / "split"
    grpo.main([*common, "--optim.iterations", "2", "--run.dir", str(split), "--run.checkpoint_every", "2"])
    grpo.main(
        [
            *common,
            "--run.dir",
            str(split),
            "--run.checkpoint_every",
            "4",
            "--run.resume",
            "true",
            "--run.resume_override",
            "optim.iterations",
            "run.checkpoint_every",
        ]
    )
    signal.signal(signal.SIGINT, old)
    a = load_checkpoint(tmp_path / "full" / "checkpoints" / "last.pt")["model"]
    b = load_checkpoint(split / "checkpoints" / "last.pt")["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    la = [r["losses/loss_objective"] for r in read_metrics(tmp_path / "full") if "losses/loss_objective" in r]
    lb = [r["losses/loss_objective"] for r in read_metrics(split) if "losses/loss_objective" in r]
    assert la == lb and len(la) == 4


def test_both_recipes_export_their_policy_for_from_pretrained(tmp_path, sft_checkpoint, load_recipe):
    """SFT exports its final policy, GRPO its selected one, as <run>/checkpoints/pretrained_model/ (LeRobot's
    layout: config.json + model.safetensors); each loads back equal to the checkpoint's weights."""
    from dial_trl.policy.pretrained import from_pretrained

    def same(directory, checkpoint):
        policy, config = from_pretrained(directory)
        want = load_checkpoint(checkpoint)["model"]
        got = policy.state_dict()
        return config.dim == 32 and want.keys() == got.keys() and all(torch.equal(want[k], got[k]) for k in want)

    assert same(sft_checkpoint.parent / "pretrained_model", sft_checkpoint)
    grpo = load_recipe("grpo_multi_intent")
    run = tmp_path / "grpo"
    old = signal.getsignal(signal.SIGINT)
    argv = ["--preset", "smoke", "--init.sft_checkpoint", str(sft_checkpoint), "--run.wandb", "false"]
    best = grpo.main([*argv, "--optim.iterations", "2", "--eval.every", "1", "--run.dir", str(run)])
    signal.signal(signal.SIGINT, old)
    assert best.name == "best.pt" and same(run / "checkpoints" / "pretrained_model", best)


def test_none_strategy_conditions_every_sample_on_null():
    from dial_trl.collectors.multi_intent import intents_and_samples
    from dial_trl.intents import NULL_INTENT

    intents, sample = assign_intents("none", 3, 8, 16)
    assert intents.shape == (3, 16) and bool((intents == NULL_INTENT).all())
    assert sample[0].tolist() == list(range(16)) and intents_and_samples("none", 8, 16) == (1, 16)


def test_iterations_whose_groups_all_have_zero_spread_leave_the_weights_unchanged(
    tmp_path, sft_checkpoint, load_recipe
):
    """With the reward floor the smoke model scores 4.0 everywhere: no group has spread, no update may happen
    (once the k3 noise between two replays of the same weights moved them: kl_to_ref 0.001 → 0.83 in 40 iterations)."""
    grpo = load_recipe("grpo_multi_intent")
    run = tmp_path / "floor"
    argv = [
        "--preset",
        "smoke",
        "--init.sft_checkpoint",
        str(sft_checkpoint),
        "--reward.floor",
        "true",
        "--optim.iterations",
        "3",
        "--eval.every",
        "100",
        "--run.dir",
        str(run),
        "--run.wandb",
        "false",
    ]
    old = signal.getsignal(signal.SIGINT)
    grpo.main(argv)
    signal.signal(signal.SIGINT, old)
    train = [r for r in read_metrics(run) if "train/zero_spread_fraction" in r]
    assert len(train) == 3 and all(r["train/zero_spread_fraction"] == 1.0 for r in train)  # the premise
    assert all(r["train/skipped"] == 1.0 and r["train/kl_to_ref"] == 0.0 for r in train)
    start = load_checkpoint(sft_checkpoint)["model"]
    end = load_checkpoint(run / "checkpoints" / "last.pt")["model"]
    assert start.keys() == end.keys()
    assert [k for k in start if not torch.equal(start[k], end[k])] == []


@pytest.mark.slow  # three / two in-process GRPO runs
def test_a_sliding_one_step_window_trains_and_resumes_exactly(tmp_path, sft_checkpoint, load_recipe, capsys):
    """--sampler.window 1 --sampler.window_random true: the window's position is drawn from the collector's
    generator, so a resumed run draws the same windows (same weights as one uninterrupted run), and before the
    first update the replay of the stored window gives the stored log-probs (the recipe's replay check)."""
    grpo = load_recipe("grpo_multi_intent")
    common = ["--preset", "smoke", "--init.sft_checkpoint", str(sft_checkpoint), "--run.wandb", "false"]
    common += ["--eval.every", "100", "--sampler.window", "1", "--sampler.window_random", "true"]
    common += ["--reward.floor", "false"]  # graded rewards: groups with spread, so the weights move
    old = signal.getsignal(signal.SIGINT)
    full = tmp_path / "full"
    grpo.main([*common, "--optim.iterations", "4", "--run.dir", str(full), "--run.checkpoint_every", "4"])
    split = tmp_path / "split"
    grpo.main([*common, "--optim.iterations", "2", "--run.dir", str(split), "--run.checkpoint_every", "2"])
    resume = ["--run.resume", "true", "--run.resume_override", "optim.iterations", "run.checkpoint_every"]
    grpo.main([*common, "--optim.iterations", "4", "--run.dir", str(split), "--run.checkpoint_every", "4", *resume])
    signal.signal(signal.SIGINT, old)
    a = load_checkpoint(full / "checkpoints" / "last.pt")["model"]
    b = load_checkpoint(split / "checkpoints" / "last.pt")["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    start = load_checkpoint(sft_checkpoint)["model"]
    assert any(not torch.equal(a[k], start[k]) for k in a)  # it trained
    assert len([r for r in read_metrics(full) if "train/ratio_mean" in r]) == 4
    assert "replay check passed" in capsys.readouterr().out


@pytest.mark.slow  # three / two in-process GRPO runs
def test_a_resume_refuses_data_other_than_its_own_checkpoints(tmp_path, sft_checkpoint, smoke_benchmark, load_recipe):
    """The SFT checkpoint retrained on other data since the GRPO run started: the resume compared the data only with
    the SFT checkpoint's hash, so it continued on the other data (rc 0, the GRPO checkpoint's hash changed)."""
    import json
    import shutil

    from dial_trl.runtime.checkpoint import save_checkpoint

    grpo = load_recipe("grpo_multi_intent")
    sft = tmp_path / "sft" / "last.pt"
    sft.parent.mkdir()
    shutil.copy(sft_checkpoint, sft)
    common = ["--preset", "smoke", "--init.sft_checkpoint", str(sft), "--run.wandb", "false"]
    common += ["--eval.every", "100", "--run.dir", str(tmp_path / "grpo"), "--run.checkpoint_every", "2"]
    old = signal.getsignal(signal.SIGINT)
    grpo.main([*common, "--optim.iterations", "2"])
    ran_on = load_checkpoint(tmp_path / "grpo" / "checkpoints" / "last.pt")["dataset_hash"]
    # "other data": a copy of the build under another content hash; the SFT checkpoint now names it
    other = tmp_path / "other-data"
    shutil.copytree(smoke_benchmark, other)
    meta = json.loads((other / "benchmark.json").read_text())
    meta["content_hash"] = "0123456789abcdef"
    (other / "benchmark.json").write_text(json.dumps(meta))
    payload = load_checkpoint(sft)
    payload["config"]["data"]["dataset"] = payload["dataset"] = str(other)
    payload["dataset_hash"] = "0123456789abcdef"
    save_checkpoint(sft, payload)
    resume = ["--run.resume", "true", "--run.resume_override", "optim.iterations"]
    with pytest.raises(SystemExit) as err:
        grpo.main([*common, "--optim.iterations", "4", *resume])
    signal.signal(signal.SIGINT, old)
    assert ran_on in str(err.value) and "0123456789abcdef" in str(err.value)
    assert load_checkpoint(tmp_path / "grpo" / "checkpoints" / "last.pt")["dataset_hash"] == ran_on


def test_a_resume_refuses_an_sft_checkpoint_retrained_at_its_path(tmp_path, sft_checkpoint, load_recipe):
    """The SFT model retrained (here: its weights changed and its intent flag flipped) at the path a GRPO run started
    from: the resume took the new checkpoint's settings (e.g. ``unconditional``) for a run trained from the old
    one. It is refused, naming both hashes, and the run's checkpoint is left as it was."""
    import hashlib
    import shutil

    from dial_trl.runtime.checkpoint import save_checkpoint

    grpo = load_recipe("grpo_multi_intent")
    sft = tmp_path / "sft" / "last.pt"
    sft.parent.mkdir()
    shutil.copy(sft_checkpoint, sft)
    original = sft.read_bytes()
    common = ["--preset", "smoke", "--init.sft_checkpoint", str(sft), "--run.wandb", "false"]
    common += ["--eval.every", "100", "--run.dir", str(tmp_path / "grpo"), "--run.checkpoint_every", "1"]
    old = signal.getsignal(signal.SIGINT)
    grpo.main([*common, "--optim.iterations", "1"])
    before = (tmp_path / "grpo" / "checkpoints" / "last.pt").read_bytes()
    payload = load_checkpoint(sft)
    recorded = load_checkpoint(tmp_path / "grpo" / "checkpoints" / "last.pt").get("sft_sha256")
    payload["unconditional"] = True
    payload["model"] = {k: v + 0.01 if v.is_floating_point() else v for k, v in payload["model"].items()}
    save_checkpoint(sft, payload)
    with pytest.raises(SystemExit) as err:
        grpo.main(
            [*common, "--optim.iterations", "2", "--run.resume", "true", "--run.resume_override", "optim.iterations"]
        )
    signal.signal(signal.SIGINT, old)
    assert "not the SFT checkpoint this run started from" in str(err.value)
    assert (tmp_path / "grpo" / "checkpoints" / "last.pt").read_bytes() == before
    assert recorded == hashlib.sha256(original).hexdigest()


TINY_VIT = '{"img_size": 64, "embed_dim": 32, "depth": 2, "num_heads": 2}'
TINY_HF = (
    '{"hidden_size": 32, "num_hidden_layers": 2, "num_attention_heads": 2, "intermediate_size": 64, '
    '"image_size": 64, "patch_size": 16}'
)
TINY_DINOV2 = (
    '{"hidden_size": 32, "num_hidden_layers": 2, "num_attention_heads": 2, "image_size": 64, "patch_size": 16}'
)


@pytest.mark.slow
@pytest.mark.parametrize(
    "package,encoder",
    [
        ("torchvision", ["--model.encoder.backend", "torchvision:resnet18", "--model.encoder.mode", "frozen"]),
        ("torchvision", ["--model.encoder.backend", "torchvision:resnet18", "--model.encoder.mode", "last_k"]),
        ("timm", ["--model.encoder.backend", "timm:vit_tiny_patch16_224", "--model.encoder.config", TINY_VIT]),
        (
            "transformers",
            ["--model.encoder.backend", "hf:siglip_vision_model", "--model.encoder.mode", "frozen"]
            + ["--model.encoder.config", TINY_HF],
        ),
        (
            "peft",
            ["--model.encoder.backend", "hf:dinov2", "--model.encoder.mode", "lora"]
            + ["--model.encoder.config", TINY_DINOV2],
        ),
    ],
    ids=["resnet18-frozen", "resnet18-last_k", "timm-vit-trainable", "hf-siglip-frozen", "hf-dinov2-lora"],
)
def test_one_sft_step_and_one_grpo_iteration_per_backbone_on_the_smoke_benchmark(
    smoke_benchmark, tmp_path, load_recipe, package, encoder
):
    """Every backend and mode through both recipes on the smoke benchmark's BEV images: SFT, then GRPO from its
    checkpoint (which rebuilds the backbone alone and passes the replay check before its first update)."""
    pytest.importorskip(package)
    old = signal.getsignal(signal.SIGINT)
    common = ["--run.threads", "1"]
    ckpt = load_recipe("sft").main(
        [*smoke_sft_argv(smoke_benchmark, tmp_path / "sft"), *encoder, *common]
        + ["--optim.steps", "1", "--eval.every", "1", "--optim.batch_size", "4", "--eval.adherence_weights", "[]"]
    )
    best = load_recipe("grpo_multi_intent").main(
        ["--preset", "smoke", "--init.sft_checkpoint", str(ckpt), "--run.dir", str(tmp_path / "grpo")]
        + ["--run.wandb", "false", "--optim.iterations", "1", "--groups.scenes_per_batch", "1", *common]
    )
    signal.signal(signal.SIGINT, old)
    payload = load_checkpoint(best)
    assert payload["kind"] == "grpo" and payload["model_config"]["image_encoder"]["backend"] == encoder[1]
