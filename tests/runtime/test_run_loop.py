"""Fault injection and bad input for the run loop: a NaN never reaches a checkpoint."""

import pytest
import torch

from dial_trl.runtime.checkpoint import load_checkpoint, nonfinite_tensors

from ..recipes.test_sft import smoke_sft_argv


def test_nan_stop_keeps_the_last_finite_checkpoint_and_names_it(tmp_path, smoke_benchmark, load_recipe, monkeypatch):
    sft = load_recipe("sft")
    calls = {"n": 0}
    real_step = torch.optim.AdamW.step

    def poisoned_step(self, *a, **k):  # weights turn NaN after step 15 while every loss stays finite
        out = real_step(self, *a, **k)
        calls["n"] += 1
        if calls["n"] == 15:
            with torch.no_grad():
                self.param_groups[0]["params"][0].fill_(float("nan"))
        return out

    monkeypatch.setattr(torch.optim.AdamW, "step", poisoned_step)
    run = tmp_path / "nan"
    with pytest.raises(SystemExit) as err:
        sft.main(
            [
                *smoke_sft_argv(smoke_benchmark, run),
                "--run.checkpoint_every",
                "10",
                "--eval.every",
                "40",
            ]
        )
    msg = str(err.value.code)
    assert "step 10)" in msg and str(run / "checkpoints" / "last.pt") in msg, msg
    payload = load_checkpoint(run / "checkpoints" / "last.pt")
    assert payload["step"] == 10 and nonfinite_tensors(payload["model"]) == []


def test_nan_before_any_checkpoint_says_none_was_written(tmp_path, smoke_benchmark, load_recipe, monkeypatch):
    sft = load_recipe("sft")
    monkeypatch.setattr(torch.nn.utils, "clip_grad_norm_", lambda *a, **k: torch.tensor(float("inf")))
    run = tmp_path / "nan0"
    with pytest.raises(SystemExit) as err:
        sft.main(smoke_sft_argv(smoke_benchmark, run))
    assert "non-finite gradient norm" in str(err.value.code) and "No checkpoint was written" in str(err.value.code)
    assert not (run / "checkpoints" / "last.pt").exists()
