"""docs/architecture.md against the code: the claims it makes that a test can read — every module has its place on
the page, the recipes keep their configs beside them and share the runtime's step loop, the GRPO loop is the
advertised TorchRL composition, a policy's interface is what the extension points say."""

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGE = (ROOT / "docs" / "architecture.md").read_text()


def section(title: str) -> str:
    return PAGE.split(f"## {title}\n", 1)[1].split("\n## ", 1)[0]


def named_on_page() -> set[str]:
    """Dotted names in backticks, with a cell's shorthand (`dial_trl.policy.actor`, `.deployment`) spelled out."""
    names = set(re.findall(r"`(dial_trl(?:\.\w+)+)", PAGE))
    for first, rest in re.findall(r"`(dial_trl(?:\.\w+)*)\.\w+`((?:, `\.\w+`)+)", PAGE):
        names |= {f"{first}.{short}" for short in re.findall(r"`\.(\w+)`", rest)}
    return names


def modules() -> list[tuple[str, str]]:
    """(dotted module, wing) of every module of the package but the package roots."""
    out = []
    for path in sorted((ROOT / "dial_trl").rglob("*.py")):
        parts = path.relative_to(ROOT).with_suffix("").parts
        if parts[-1] == "__init__":
            parts = parts[:-1]
            if len(parts) <= 2:
                continue
        wing = parts[1] if parts[1] in ("runtime", "reproduce") else "library"
        out.append((".".join(parts), wing))
    return out


def placed(module: str, wing: str, names: set[str]) -> bool:
    """Whether the page gives ``module`` a place: its own name (or one inside it), a library package's row that
    holds it, or — in the runtime's and reproduction's paragraphs — its short name in backticks."""
    for name in names:
        package = (ROOT / name.replace(".", "/")).is_dir() and name not in ("dial_trl.runtime", "dial_trl.reproduce")
        if name == module or name.startswith(module + ".") or (package and module.startswith(name + ".")):
            return True
    title = {"runtime": "The runtime", "reproduce": "The reproduction"}.get(wing)
    return title is not None and f"`{module.split('.')[2]}`" in section(title)


def test_every_module_has_its_place_on_the_architecture_page():
    names = named_on_page()
    assert [m for m, wing in modules() if not placed(m, wing, names)] == []


def test_a_module_the_page_does_not_name_is_found():
    names = named_on_page()
    assert placed("dial_trl.policy.actor", "library", names) and placed("dial_trl.policy.deployment", "library", names)
    assert placed("dial_trl.evaluation.best_of_k", "library", names)  # its package's row
    assert placed("dial_trl.runtime.run_dir", "runtime", names)
    assert not placed("dial_trl.policy.no_such_module", "library", names)
    assert not placed("dial_trl.runtime.no_such_module", "runtime", names)


def parse_config_classes(path: Path) -> list[str]:
    tree = ast.parse(path.read_text())
    calls = [n for n in ast.walk(tree) if isinstance(n, ast.Call) and ast.unparse(n.func) == "parse_config"]
    return [name for c in calls if (name := ast.unparse(c.args[0]))[:1].isupper()]  # a class, not a variable


@pytest.mark.parametrize("recipe", sorted(p.stem for p in (ROOT / "recipes").glob("*.py") if parse_config_classes(p)))
def test_a_recipe_reads_its_config_from_the_module_beside_it(recipe):
    """ "its config classes live beside it in recipes/configuration_<name>.py" (docs/architecture.md, The runtime)."""
    source = (ROOT / "recipes" / f"{recipe}.py").read_text()
    tree = ast.parse(source)
    defined = {n.name for n in tree.body if isinstance(n, ast.ClassDef)}
    for cls in parse_config_classes(ROOT / "recipes" / f"{recipe}.py"):
        assert cls not in defined, f"recipes/{recipe}.py defines {cls}"
        assert re.search(rf"from recipes\.configuration_\w+ import [^\n]*\b{cls}\b", source), cls


@pytest.mark.parametrize("recipe", ["sft", "grpo_multi_intent"])
def test_both_training_recipes_run_the_runtime_step_loop(recipe):
    """``run_loop`` (``TrainingRun``) is "what both recipes' own step loops call"."""
    source = (ROOT / "recipes" / f"{recipe}.py").read_text()
    assert "from dial_trl.runtime.run_loop import TrainingRun" in source
    assert "TrainingRun.open(" in source and "run.step_done(" in source and "run.finish(" in source


def function_source(path: Path, name: str) -> str:
    tree = ast.parse(path.read_text())
    return ast.unparse(next(n for n in ast.walk(tree) if isinstance(n, ast.FunctionDef) and n.name == name))


def test_the_grpo_loop_is_the_advertised_composition():
    """collect, update (``buffer.extend(batch)``, ``for minibatch in buffer: grpo_update(...)``), evaluate,
    checkpoint (The runtime; the README's composition), in a recipe of at most ~200 lines."""
    main = function_source(ROOT / "recipes" / "grpo_multi_intent.py", "main")
    assert "collector.next()" in main and "update_on(batch" in main and "run.step_done(" in main
    update = ast.parse(function_source(ROOT / "recipes" / "grpo_parts.py", "update_on"))
    calls = [ast.unparse(n.func) for n in ast.walk(update) if isinstance(n, ast.Call)]
    assert "parts.buffer.extend" in calls and "grpo_update" in calls
    loops = [n for n in ast.walk(update) if isinstance(n, ast.For) and ast.unparse(n.iter) == "parts.buffer"]
    assert loops and any(isinstance(n, ast.Call) and ast.unparse(n.func) == "grpo_update" for n in ast.walk(loops[0]))
    assert len((ROOT / "recipes" / "grpo_multi_intent.py").read_text().splitlines()) <= 210


def test_a_policy_has_the_interface_the_extension_points_name():
    """ "Anything with encode, velocity, intent_logits, normalizer, observation_keys and set_precision"."""
    from dial_trl.policy import FlowPolicy
    from dial_trl.policy.normalizer import Normalizer

    text = section("Extension points")
    for name in ("encode", "velocity", "intent_logits", "normalizer", "observation_keys", "set_precision"):
        assert f"`{name}" in text
        assert hasattr(FlowPolicy(Normalizer.identity(), dim=32), name), name
    vla = pytest.importorskip("dial_trl.policy.vla", exc_type=ImportError)
    for name in ("encode", "velocity", "intent_logits", "set_precision", "observation_keys"):
        assert hasattr(vla.SmolVLAFlowPolicy, name), name


def test_the_deployed_rfs_is_the_deployment_decode():
    """ "every evaluation of the deployed policy goes through [deploy]" (Data flow): ``evaluate_on_pool`` calls it."""
    tree = ast.parse((ROOT / "dial_trl" / "evaluation" / "rfs_eval.py").read_text())
    fn = next(n for n in tree.body if isinstance(n, ast.FunctionDef) and n.name == "evaluate_on_pool")
    assert any(isinstance(n, ast.Call) and ast.unparse(n.func) == "deploy" for n in ast.walk(fn))
