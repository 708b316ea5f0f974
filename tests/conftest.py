"""Shared fixtures. Tests never reach the network: W&B is disabled and the hubs are offline."""

import os

os.environ.setdefault("WANDB_MODE", "disabled")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")

import pytest  # noqa: E402


@pytest.fixture(scope="session")
def smoke_benchmark(tmp_path_factory):
    """The smoke preset, built once per test session (~15 s on 2 cores)."""
    from dial_trl.benchmark.build import PRESETS, build_benchmark

    return build_benchmark(tmp_path_factory.mktemp("bench") / "smoke", PRESETS["smoke"], workers=2)
