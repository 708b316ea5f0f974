"""Code hygiene is part of the test command: `ruff format` (the formatting is the formatter's, never hand-kept)
and `ruff check` (lint rules in pyproject.toml) over the whole repository."""

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
RUFF = shutil.which("ruff", path=str(Path(sys.executable).parent)) or shutil.which("ruff")


@pytest.mark.skipif(RUFF is None, reason="ruff is not installed (it is in requirements.lock)")
@pytest.mark.parametrize("args", [["format", "--check", "--diff"], ["check", "--no-fix"]], ids=["format", "lint"])
def test_ruff(args):
    done = subprocess.run([RUFF, *args, "."], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, (done.stdout + done.stderr)[-4000:]


def _tracked(*suffixes: str) -> list[Path]:
    out = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True)
    if out.returncode != 0:  # not a git checkout (e.g. an sdist): walk the tree instead
        return [p for s in suffixes for p in ROOT.rglob(f"*{s}") if ".venv" not in p.parts]
    return [ROOT / f for f in out.stdout.splitlines() if f.endswith(suffixes) and (ROOT / f).exists()]


#: Paths of the authors' private folders beside the checkout (built here so this file does not contain them).
OUTSIDE_MARKERS = tuple("/".join(parts) for parts in (("..", "shared"), ("shared", "specs"), ("shared", "seed")))


def test_nothing_refers_outside_the_repository():
    """The specs the code follows live in docs/specs/; no file points at the authors' private folders."""
    bad = [
        f"{p.relative_to(ROOT)}:{i}"
        for p in _tracked(".py", ".md", ".yaml", ".toml", ".sh")
        for i, line in enumerate(p.read_text(errors="replace").splitlines(), 1)
        if any(marker in line for marker in OUTSIDE_MARKERS)
    ]
    assert bad == []
    assert {p.name for p in (ROOT / "docs" / "specs").glob("*.md")} >= {
        "rfs.md",
        "flow_sampling.md",
        "torchrl.md",
        "wod_e2e.md",
    }


def test_relative_links_in_the_docs_resolve():
    import re

    broken = []
    for doc in [ROOT / "README.md", ROOT / "reports" / "README.md", *(ROOT / "docs").rglob("*.md")]:
        for target in re.findall(r"\]\(([^)#\s]+)\)", doc.read_text()):
            if "://" not in target and not (doc.parent / target).exists():
                broken.append(f"{doc.relative_to(ROOT)} -> {target}")
    assert broken == []


def test_library_settings_are_keyword_only():
    """No function in dial_trl/ takes more than five positional parameters (settings go after ``*``)."""
    import ast

    wide = []
    for p in sorted((ROOT / "dial_trl").rglob("*.py")):
        for node in ast.walk(ast.parse(p.read_text())):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                pos = [a.arg for a in node.args.posonlyargs + node.args.args if a.arg not in ("self", "cls")]
                if len(pos) > 5:
                    wide.append(f"{p.relative_to(ROOT)}:{node.lineno} {node.name}({', '.join(pos)})")
    assert wide == []
