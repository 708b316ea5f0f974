"""The project's layout and environment guarantees."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_import_datasets_from_repo_root_gets_the_installed_package():
    out = subprocess.run(
        [sys.executable, "-c", "import datasets, os; print(os.path.realpath(datasets.__file__))"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=True,
    ).stdout.strip()
    assert "site-packages" in out, out
    assert not out.startswith(str(ROOT / "datasets")), out
    assert not (ROOT / "datasets" / "__init__.py").exists()


def test_the_stack_imports_together():
    import importlib.metadata as metadata

    code = "import dial_trl, torchrl, tensordict, lerobot, highway_env, wandb; print(torchrl.__version__)"
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == metadata.version("torchrl")  # the one installed (the lock's: test_packaging)


def test_ci_runs_the_readme_test_command():
    readme = (ROOT / "README.md").read_text()
    ci = (ROOT / ".ci" / "run").read_text()
    assert "bash tools/run.sh test" in readme
    assert "bash tools/run.sh test" in ci
