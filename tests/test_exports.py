"""Every subpackage exports its public API and imports on its own: each is imported first into an interpreter
with no dial_trl module loaded (third-party packages stay loaded, so this is quick), which fails on an import
cycle inside dial_trl that a different import order would hide."""

import subprocess
import sys

PACKAGES = {
    "dial_trl.objectives": ["FlowMatchingLoss", "MultiIntentGRPOLoss", "group_relative_advantages", "grpo_update"],
    "dial_trl.envs": ["SceneBanditEnv"],
    "dial_trl.collectors": ["MultiIntentCollector", "intents_and_samples", "split_group"],
    "dial_trl.policy": ["IntentFlowActor", "DeploymentPolicy", "FlowPolicy", "Normalizer"],
    "dial_trl.rewards": ["rater_feedback_score", "shaped_rfs"],
    "dial_trl.evaluation": ["evaluate_on_pool", "expected_best_of_k"],
    "dial_trl.wod": ["convert_wod_e2e", "build_submission"],
}

CODE = """
import importlib, sys
import torch, torchrl, tensordict  # noqa: F401
packages = {packages!r}
for name, exported in packages.items():
    for m in [m for m in sys.modules if m == "dial_trl" or m.startswith("dial_trl.")]:
        del sys.modules[m]
    mod = importlib.import_module(name)
    missing = [e for e in exported if e not in getattr(mod, "__all__", ()) or not hasattr(mod, e)]
    assert not missing, (name, missing)
print("ok", len(packages))
"""


def test_every_subpackage_exports_its_api_and_imports_alone():
    out = subprocess.run([sys.executable, "-c", CODE.format(packages=PACKAGES)], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.split() == ["ok", str(len(PACKAGES))]


def test_the_package_root_exports_the_public_api_lazily():
    code = (
        "import sys, dial_trl\n"
        "assert 'torch' not in sys.modules, 'import dial_trl loaded torch'\n"
        "from dial_trl import MultiIntentGRPOLoss, IntentFlowActor, INTENT_NAMES\n"
        "import dial_trl.objectives, dial_trl.policy\n"
        "assert MultiIntentGRPOLoss is dial_trl.objectives.MultiIntentGRPOLoss\n"
        "assert IntentFlowActor is dial_trl.policy.IntentFlowActor and len(INTENT_NAMES) == 8\n"
        "assert all(hasattr(dial_trl, n) for n in dial_trl.__all__)\n"
        "print('ok')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.split() == ["ok"]


def test_the_distribution_declares_ranges_and_ships_its_type_marker():
    import tomllib
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    project = tomllib.loads((root / "pyproject.toml").read_text())
    deps = project["project"]["dependencies"]
    assert not [d for d in deps if "==" in d], "exact pins belong in requirements.lock"
    assert (root / "dial_trl" / "py.typed").exists()
    assert "py.typed" in project["tool"]["setuptools"]["package-data"]["dial_trl"]
