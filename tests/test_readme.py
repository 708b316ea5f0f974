"""The README's composition example runs as written and trains: one multi-intent GRPO loop on synthetic scenes."""

import re
from pathlib import Path

import torch
from tensordict import TensorDict

ROOT = Path(__file__).resolve().parents[1]


def readme_example() -> str:
    text = (ROOT / "README.md").read_text()
    section = text.split("## Compose it in your own TorchRL project", 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```python\n(.*?)```", section, re.S)
    assert len(blocks) == 1, "the composition section holds one python block"
    return blocks[0]


def test_the_readme_composition_example_is_short_and_runs():
    code = readme_example()
    assert len(code.strip().splitlines()) <= 25
    scope: dict = {}
    exec(compile(code, "README.md", "exec"), scope)
    batch, stats, actor = scope["batch"], scope["stats"], scope["actor"]
    assert batch.batch_size == torch.Size([2, 16])
    # every scene's group holds the eight intents twice each (C = 8, S = 2)
    intents = batch["intent"].reshape(2, 16)
    for g in range(2):
        assert torch.bincount(intents[g], minlength=8).tolist() == [2] * 8
    # the rewards differ within a scene, so the clipped objective moved the weights
    assert float(batch["next", "reward"].reshape(2, 16).std(-1).min()) > 0
    assert stats["zero_spread_fraction"] == 0.0 and stats["skipped"] == 0.0
    assert scope["collector"]._batches == 3  # total_frames = 3 batches of G x K
    current = TensorDict.from_module(actor).data
    start = scope["loss_fn"].reference_params.data  # the weights the loss froze when it was built
    moved = [k for k in current.keys(True, True) if not torch.equal(current[k], start[k])]
    assert moved, "three updates with non-zero advantages left every weight where it started"
    assert all(torch.isfinite(p).all() for p in actor.parameters())
