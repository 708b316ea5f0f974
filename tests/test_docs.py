"""The examples of docs/api.md run as written (doctest, one shared namespace, in page order), and every page names
only code and files that exist."""

import doctest
import logging
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_api_page_examples_run():
    import torchrl  # noqa: F401  (it sets its logger to INFO when first imported)

    logging.getLogger("torchrl").setLevel(logging.WARNING)  # its INFO lines would read as example output
    failures, tried = doctest.testfile(
        str(ROOT / "docs" / "api.md"), module_relative=False, optionflags=doctest.NORMALIZE_WHITESPACE, verbose=False
    )
    assert tried >= 30, f"only {tried} examples found"
    assert failures == 0, f"{failures} of {tried} examples in docs/api.md failed (see the captured output)"


#: A backticked dotted name of the package in a page (``dial_trl.policy.vla.SmolVLAFlowPolicy``) or a backticked
#: path of the checkout (``dial_trl/policy/vla.py``, ``recipes/configs/sft/smoke.yaml``, ``tools/bench_vla.py``).
DOTTED = re.compile(r"`(dial_trl(?:\.\w+)+)")
PATH = re.compile(r"`((?:dial_trl|recipes|tools|tests|docs|reports)/[\w./-]+\.(?:py|md|yaml|sh|json))")
PAGES = ("README.md", *(f"docs/{p.name}" for p in sorted((ROOT / "docs").glob("*.md"))))


def resolves(dotted: str) -> bool:
    """Whether ``dotted`` names a module of the package or an attribute of one (a class's attribute included)."""
    import importlib

    parts = dotted.split(".")
    for cut in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:cut]))
        except ImportError:
            continue
        try:
            for name in parts[cut:]:
                obj = getattr(obj, name)
        except AttributeError:
            return False
        return True
    return False


def test_a_name_that_is_gone_does_not_resolve():
    assert resolves("dial_trl.policy.vla.SmolVLAFlowPolicy") and resolves("dial_trl.flow_time.NUM_STEPS")
    assert not resolves("dial_trl.policy.vla.NoSuchThing") and not resolves("dial_trl.no_such_module")


def test_the_pages_name_only_code_and_files_that_exist():
    """Every package name and checkout path the README and the docs pages cite in backticks is there: a page
    cannot keep naming a function after a rename, or a file after a move."""
    missing = []
    for page in PAGES:
        text = (ROOT / page).read_text()
        missing += [f"{page}: {d}" for d in sorted(set(DOTTED.findall(text))) if not resolves(d)]
        missing += [f"{page}: {p}" for p in sorted(set(PATH.findall(text))) if not (ROOT / p).exists()]
    assert not missing, "\n".join(missing)


def tool_options(path: Path) -> set[str]:
    """The ``--`` options of a tool, read from its source (no import): the dotted fields of the config class it
    hands to ``parse_config``, groups included, and what ``parse_config`` and ``run_cli`` add."""
    import ast

    tree = ast.parse(path.read_text())
    classes = {n.name: n for n in tree.body if isinstance(n, ast.ClassDef)}
    calls = [n for n in ast.walk(tree) if isinstance(n, ast.Call) and ast.unparse(n.func) == "parse_config"]
    assert len(calls) == 1, f"{path.name}: one parse_config call expected"

    def fields(name: str, prefix: str = "") -> set[str]:
        out = set()
        for node in classes[name].body:
            if isinstance(node, ast.AnnAssign):
                field = prefix + node.target.id
                value = node.value
                is_group = isinstance(value, ast.Call) and ast.unparse(value.func) == "group"
                out |= fields(ast.unparse(value.args[0]), field + ".") | {field} if is_group else {field}
        return out

    return fields(ast.unparse(calls[0].args[0])) | {"help", "config_path", "debug"}


#: ``tools/NAME.py`` followed by its arguments, to the end of the line (a trailing backslash continues it), a
#: backtick or a pipe.
TOOL_COMMAND = re.compile(r"tools/(\w+)\.py((?:[^\S\n]+(?:\\\n)?[^\s`|]+)*)")
COMMAND_TEXTS = (
    *PAGES,
    "reports/perf.md",
    "reports/README.md",
    *(f"tools/{p.name}" for p in (ROOT / "tools").glob("*.py")),
)


def test_the_tool_options_the_pages_show_exist():
    """Every ``--option`` a page or a tool's own usage shows after ``tools/NAME.py`` is an option of that tool: the
    tools took argparse's ``--num-steps`` once and draccus's ``--num_steps`` (the recipes' spelling) now."""
    options = {p.stem: tool_options(p) for p in (ROOT / "tools").glob("*.py")}
    wrong = []
    for text_path in COMMAND_TEXTS:
        for tool, args in TOOL_COMMAND.findall((ROOT / text_path).read_text()):
            if tool not in options:
                continue
            for flag in re.findall(r"(?<![\w-])--([\w.-]+)", args):
                if flag.split("=")[0] not in options[tool]:
                    wrong.append(f"{text_path}: tools/{tool}.py --{flag}")
    assert not wrong, "\n".join(sorted(set(wrong)))


def test_tool_options_are_read_from_the_source():
    opts = tool_options(ROOT / "tools" / "convert_wod_e2e.py")
    assert {"input", "launcher", "launcher.parts_per_job", "verify_crc"} <= opts and "parts_per_job" not in opts
