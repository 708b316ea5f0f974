"""Code hygiene is part of the test command: `ruff format` (the formatting is the formatter's, never hand-kept)
and `ruff check` (lint rules in pyproject.toml) over the whole repository; and what a user reads speaks about the
product, not about how it was made: code, help texts, docs, tests and reports cite the paper section or the dated
report that measured a thing, a default that is not DIAL's says "not in DIAL", and the project's history lives in
CHANGELOG.md alone. Every recipe's --help is plain text (no reStructuredText roles or literals)."""

import re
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
    broken = []
    for doc in [
        ROOT / "README.md",
        ROOT / "CHANGELOG.md",
        *(ROOT / "reports").rglob("*.md"),
        *(ROOT / "docs").rglob("*.md"),
    ]:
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


#: Work-log vocabulary: work-period numbers, waves, issue numbers, the "ours" attribution. Each pattern is written
#: so that its own source text does not match it.
HISTORY = re.compile(
    r"\bsess(?:ions?)[ -]\d+"
    r"|\bwav(?:e)[ -]?\d"
    r"|\biss(?:ue)s? ?#\d+"
    r"|\((?:ours)\b"
    r"|\bou(?:rs), not DIAL",
    re.IGNORECASE,
)
#: reStructuredText that a terminal shows raw: ``literal`` and :role:`target`.
MARKUP = re.compile(r"``|:[a-z]+:`")
#: The one place history belongs, and the lock file (machine-written).
HISTORY_EXEMPT = {"CHANGELOG.md"}
RECIPES = ("sft", "grpo_multi_intent", "report", "closed_loop", "main_job")


def history_hits(text: str) -> list[str]:
    return [m.group(0) for m in HISTORY.finditer(text)]


def test_the_history_patterns_fire_on_work_log_phrases_and_not_on_ordinary_words():
    # built at run time, so this file's source holds none of them
    for phrase in (
        "sess" + "ion 14",
        "Sess" + "ions 5-6",
        "wav" + "e-2 recipe",
        "wav" + "e 1",
        "iss" + "ue #19",
        "(our" + "s)",
        "(our" + "s: a label)",
        "our" + "s, not DIAL's",
    ):
        assert history_hits(f"a default from {phrase} here"), phrase
    for fine in ("a training session", "the wave of traffic", "an issue with the lock", "not ours", "yours"):
        assert not history_hits(fine), fine


def test_no_tracked_file_carries_the_work_log():
    hits = []
    for f in _tracked(".py", ".md", ".yaml", ".yml", ".toml", ".sh", ".txt", ".json", ".cfg"):
        if f.name in HISTORY_EXEMPT:
            continue
        text = f.read_text(errors="replace")
        for n, line in enumerate(text.splitlines(), 1):
            for h in history_hits(line):
                hits.append(f"{f.relative_to(ROOT)}:{n}: {h!r}")
    assert not hits, "history belongs in CHANGELOG.md; cite a dated report or 'not in DIAL' instead:\n" + "\n".join(
        hits[:40]
    )


@pytest.mark.parametrize("recipe", RECIPES)
def test_recipe_help_is_plain_text_without_history(recipe):
    done = subprocess.run(
        [sys.executable, str(ROOT / "recipes" / f"{recipe}.py"), "--help"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    text = done.stdout
    assert "usage" in text.lower()
    assert not history_hits(text), history_hits(text)
    assert not MARKUP.findall(text), [line for line in text.splitlines() if MARKUP.search(line)][:5]


def test_every_tool_reads_the_recipes_options_and_says_what_each_does():
    """Every tool parses its command line as the recipes do (``parse_config``: draccus's ``--name value``, YAML
    values, ``--config_path``, one-line errors), never argparse's own flags, and every option has a help (flags of
    tools/adherence.py and bench_actor.py once had none)."""
    import ast

    argparse_users, bare = [], []
    for path in sorted((ROOT / "tools").glob("*.py")):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.Call) and ast.unparse(node.func).endswith(("add_argument", "ArgumentParser")):
                argparse_users.append(f"{path.name}:{node.lineno}")
            if isinstance(node, ast.Call) and ast.unparse(node.func) == "option":
                help_text = node.args[1] if len(node.args) > 1 else None
                if not (isinstance(help_text, ast.Constant | ast.JoinedStr) and ast.unparse(help_text).strip("'\" f")):
                    bare.append(f"{path.name}:{node.lineno}")
        if not any(isinstance(n, ast.Call) and ast.unparse(n.func) == "parse_config" for n in ast.walk(tree)):
            argparse_users.append(f"{path.name}: no parse_config")
    assert argparse_users == [] and bare == []


def test_the_tests_mirror_the_package():
    """Every module of dial_trl has ``tests/<subpackage>/test_<module>.py`` (a new module needs its mirror)."""
    unmirrored = []
    for path in sorted((ROOT / "dial_trl").rglob("*.py")):
        if path.name == "__init__.py":
            continue
        rel = path.relative_to(ROOT / "dial_trl")
        if not (ROOT / "tests" / rel.parent / f"test_{path.stem}.py").exists():
            unmirrored.append(".".join(rel.with_suffix("").parts))
    assert unmirrored == []


#: The most lines a function of the library or a recipe may take, its docstring aside: past it, a function does
#: several things that read better as named pieces.
MAX_FUNCTION_LINES = 80


def function_lengths(source: str) -> dict[str, int]:
    """``name`` → lines of every function (methods and nested ones included) of ``source``, counted from its
    ``def`` to its last line, less its docstring's lines."""
    import ast

    out = {}
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            first = node.body[0]
            doc = (
                isinstance(first, ast.Expr)
                and isinstance(first.value, ast.Constant)
                and isinstance(first.value.value, str)
            )
            doc_lines = first.end_lineno - first.lineno + 1 if doc else 0
            out[f"{node.name}:{node.lineno}"] = node.end_lineno - node.lineno + 1 - doc_lines
    return out


def test_function_lengths_are_counted_without_the_docstring():
    source = 'def f(x):\n    """One.\n\n    Three."""\n    y = x\n    return y\n\n\ndef g():\n    pass\n'
    assert function_lengths(source) == {"f:1": 3, "g:9": 2}


def test_no_library_or_recipe_function_is_over_the_limit():
    files = [p for p in _tracked(".py") if p.relative_to(ROOT).parts[0] in ("dial_trl", "recipes")]
    long = [
        f"{p.relative_to(ROOT)}:{name} ({n} lines)"
        for p in files
        for name, n in function_lengths(p.read_text()).items()
        if n > MAX_FUNCTION_LINES
    ]
    assert files and not long, f"over {MAX_FUNCTION_LINES} lines (split by concern): {long}"
