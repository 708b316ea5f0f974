"""The package's three wings (docs/architecture.md): the library (every ``dial_trl`` package but the two below)
imports neither :mod:`dial_trl.runtime` nor :mod:`dial_trl.reproduce`; the runtime never imports the
reproduction. Read from the source, every import statement counts — at module level or inside a function — except
type-only imports under ``if TYPE_CHECKING:``."""

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "dial_trl"


def wing(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 and parts[1] in ("runtime", "reproduce") else "library"


def module_name(path: Path) -> str:
    rel = path.relative_to(PACKAGE.parent).with_suffix("")
    parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
    return ".".join(parts)


def imported_modules(path: Path) -> set[str]:
    """Every dial_trl module an import statement of ``path`` names, outside ``if TYPE_CHECKING:`` blocks."""
    tree = ast.parse(path.read_text())
    skip: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            skip.update(id(n) for stmt in node.body for n in ast.walk(stmt))
    found = set()
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.add(node.module)
            found.update(f"{node.module}.{a.name}" for a in node.names)  # `from dial_trl import runtime`
    return {m for m in found if m == "dial_trl" or m.startswith("dial_trl.")}


def crossings() -> list[str]:
    allowed = {
        "library": {"library"},
        "runtime": {"library", "runtime"},
        "reproduce": {"library", "runtime", "reproduce"},
    }
    bad = []
    for path in sorted(PACKAGE.rglob("*.py")):
        here = module_name(path)
        for target in sorted(imported_modules(path)):
            if wing(target) not in allowed[wing(here)]:
                bad.append(f"{here} ({wing(here)}) imports {target} ({wing(target)})")
    return bad


def test_the_library_imports_neither_the_runtime_nor_the_reproduction_and_the_runtime_not_the_reproduction():
    assert crossings() == []


def test_the_layering_check_sees_imports_inside_functions_and_ignores_type_only_ones(tmp_path):
    """The checker itself: a function-level import counts, a TYPE_CHECKING one does not."""
    src = tmp_path / "m.py"
    src.write_text(
        "from typing import TYPE_CHECKING\n"
        "if TYPE_CHECKING:\n    from dial_trl.runtime.distributed import Distributed\n"
        "def f():\n    from dial_trl.reproduce import report\n"
        "from dial_trl import keys\n"
    )
    assert imported_modules(src) == {"dial_trl", "dial_trl.keys", "dial_trl.reproduce", "dial_trl.reproduce.report"}
    assert wing("dial_trl.reproduce.report") == "reproduce" and wing("dial_trl.policy.model") == "library"
    assert wing("dial_trl.runtime") == "runtime"


#: Inside the library, imports that would point the wrong way (outside ``if TYPE_CHECKING:``): the runtime never
#: imports the objectives (the algorithm lives in the library; ``dial_trl.objectives.grpo_update`` is the GRPO
#: update), and the benchmark builder never imports the evaluation (what it measures of its data lives with the
#: data's concepts, e.g. P1 in ``dial_trl.intents``).
FORBIDDEN = {"dial_trl.runtime": "dial_trl.objectives", "dial_trl.benchmark": "dial_trl.evaluation"}


def test_the_runtime_knows_no_algorithm_and_the_benchmark_no_evaluation():
    bad = []
    for path in sorted(PACKAGE.rglob("*.py")):
        here = module_name(path)
        for source, target in FORBIDDEN.items():
            if here == source or here.startswith(source + "."):
                bad += [f"{here} imports {m}" for m in sorted(imported_modules(path)) if m.startswith(target)]
    assert bad == []
