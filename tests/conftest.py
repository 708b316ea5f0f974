"""Shared fixtures. Tests never reach the network: W&B is disabled and the hubs are offline."""

import os

os.environ.setdefault("WANDB_MODE", "disabled")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")
# Idle OpenMP threads sleep (dial_trl/threads.py): set before torch loads, inherited by subprocess recipes.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import pytest  # noqa: E402


@pytest.fixture(scope="session")
def smoke_benchmark(tmp_path_factory):
    """The smoke preset, built once per test session (~15 s on 2 cores)."""
    from dial_trl.benchmark.build import PRESETS, build_benchmark

    return build_benchmark(tmp_path_factory.mktemp("bench") / "smoke", PRESETS["smoke"], workers=2)


@pytest.fixture(scope="session")
def load_recipe():
    """Import ``recipes/<name>.py`` as a module (recipes are scripts, not a package)."""
    import importlib.util
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]

    def load(name):
        spec = importlib.util.spec_from_file_location(f"recipe_{name}", root / "recipes" / f"{name}.py")
        mod = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = mod  # dataclasses resolve string annotations through sys.modules
        spec.loader.exec_module(mod)
        return mod

    return load
