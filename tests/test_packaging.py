"""The wheel a user installs: built from a copy of the checkout, inspected (file list, metadata), and installed into
a fresh virtual environment that already holds the locked stack, where it imports from its own site-packages.

What it must hold is computed from the source, not listed by hand: every non-stdlib package the library imports
is declared (as a dependency or in an extra), a package only an extra provides is never imported when a module
loads (outside the subpackage that needs that extra), and every file under ``dial_trl/`` is in the wheel."""

import ast
import functools
import importlib.metadata as metadata
import re
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from email.parser import Parser
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: A package only an extra provides may be imported at module level inside this subpackage only.
EXTRA_HOMES = {"wod": "dial_trl/wod/"}


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    """The wheel of a copy of the checkout (the build writes build/ and *.egg-info beside its sources)."""
    src = tmp_path_factory.mktemp("src")
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, src / name)
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
    for folder in ("dial_trl", "recipes"):  # recipes/ is there, as in a checkout, and must stay out of the wheel
        shutil.copytree(ROOT / folder, src / folder, ignore=ignore)
    out = tmp_path_factory.mktemp("wheel")
    cmd = [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-index", "-q"]
    done = subprocess.run([*cmd, "-w", str(out), str(src)], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-3000:]
    (built,) = out.glob("dial_trl-*.whl")
    return built


def wheel_metadata(wheel: Path) -> tuple[list[str], dict]:
    with zipfile.ZipFile(wheel) as zf:
        names = zf.namelist()
        (meta_name,) = [n for n in names if n.endswith(".dist-info/METADATA")]
        meta = Parser().parsestr(zf.read(meta_name).decode())
    return names, meta


def requirements(meta) -> dict[str, set[str]]:
    """Distribution name (normalised) -> the extras that require it ("" for the base dependencies)."""
    out: dict[str, set[str]] = {}
    for req in meta.get_all("Requires-Dist") or []:
        name = re.split(r"[\s<>=!~;\[(]", req, maxsplit=1)[0]
        extra = re.search(r"extra\s*==\s*['\"]([^'\"]+)['\"]", req)
        out.setdefault(normalise(name), set()).add(extra.group(1) if extra else "")
    return out


def normalise(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


@functools.cache
def third_party_imports() -> dict[str, dict[str, bool]]:
    """Imported module (dotted, as written) -> {source file: imported at module level}, over dial_trl/."""
    found: dict[str, dict[str, bool]] = {}
    for path in sorted((ROOT / "dial_trl").rglob("*.py")):
        tree = ast.parse(path.read_text())
        top_level = {id(node) for node in tree.body}
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            else:
                continue
            for name in names:
                root = name.split(".")[0]
                if root == "dial_trl" or root in sys.stdlib_module_names or root == "__future__":
                    continue
                rel = str(path.relative_to(ROOT))
                found.setdefault(name, {})
                found[name][rel] = found[name].get(rel, False) or id(node) in top_level
    return found


@functools.cache
def distributions_of() -> dict[str, list[str]]:
    """Top-level import name -> the installed distributions providing it (one scan of the environment)."""
    return metadata.packages_distributions()


@functools.cache
def providers(module: str) -> frozenset[str]:
    """The installed distributions that provide ``module`` (a namespace such as ``google`` has several: the
    one that holds the submodule is chosen)."""
    dists = distributions_of().get(module.split(".")[0], [])
    if len(dists) > 1 and "." in module:
        sub = module.split(".")[1]
        dists = [
            d for d in dists if any(str(f).startswith(f"{module.split('.')[0]}/{sub}") for f in metadata.files(d) or [])
        ]
    return frozenset(normalise(d) for d in dists)


def test_the_wheel_holds_the_library_only_with_every_source_and_data_file(wheel):
    names, meta = wheel_metadata(wheel)
    roots = {n.split("/")[0] for n in names}
    assert roots == {"dial_trl", f"dial_trl-{meta['Version']}.dist-info"}, roots  # no top-level recipes/
    expected = {str(p.relative_to(ROOT)) for p in (ROOT / "dial_trl").rglob("*") if p.is_file()}
    expected = {n for n in expected if "__pycache__" not in n and not n.endswith(".pyc")}
    assert expected - set(names) == set()  # e.g. the WOD proto schema and py.typed ship with the code
    assert meta["Name"] == "dial-trl" and meta["Requires-Python"] == "<3.13,>=3.12"


def test_every_imported_package_is_declared_and_extras_load_only_when_used(wheel):
    _, meta = wheel_metadata(wheel)
    declared = requirements(meta)
    assert set(meta.get_all("Provides-Extra")) >= {"viz", "wod", "dev"}
    assert "torch" in declared and declared["torch"] == {""}
    for req in meta.get_all("Requires-Dist"):
        if "extra ==" not in req:
            assert re.search(r"[<>=~]", req), f"unbounded dependency {req}"
    missing, eager = [], []
    for module, files in sorted(third_party_imports().items()):
        dists = providers(module)
        assert dists, f"{module} (imported by {sorted(files)}) is not installed"
        extras = set().union(*(declared.get(d, set()) for d in dists))
        if not extras:
            missing.append(f"{module} -> {sorted(dists)}")
        elif "" not in extras:
            homes = tuple(EXTRA_HOMES[e] for e in extras if e in EXTRA_HOMES)
            eager += [f"{module} at module level in {f}" for f, top in files.items() if top and not f.startswith(homes)]
    assert not missing, f"imported but not declared: {missing}"
    assert not eager, f"an extra's package would be needed to import the library: {eager}"
    unused = {d for d, e in declared.items() if "" in e} - {d for m in third_party_imports() for d in providers(m)}
    # the one base dependency dial_trl does not import itself: lerobot's dataset reader needs it, and lerobot is
    # installed without its `dataset` extra (that would pull torchcodec, which needs a system FFmpeg)
    assert unused == {"pandas"}, unused


@pytest.mark.slow
def test_the_wheel_installs_into_a_fresh_environment_beside_the_stack_and_imports(wheel, tmp_path):
    env = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(env)], check=True)
    python = env / "bin" / "python"
    site = subprocess.run(
        [str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout.strip()
    # the stack: this environment's packages, after the fresh one's own (its .pth files are not processed, so the
    # checkout's editable install is not seen)
    (Path(site) / "stack.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    cmd = [str(python), "-m", "pip", "install", "--no-deps", "--no-index", "-q", str(wheel)]
    done = subprocess.run(cmd, capture_output=True, text=True, cwd=tmp_path)
    assert done.returncode == 0, done.stderr[-3000:]
    code = (
        "import importlib.metadata as m, importlib.util as u\n"
        "import dial_trl\n"
        "from dial_trl import MultiIntentGRPOLoss, IntentFlowActor\n"
        "from dial_trl.wod.proto import PROTO_FILE\n"
        "print(dial_trl.__file__)\n"
        "print(m.version('dial-trl'), PROTO_FILE.is_file(), u.find_spec('recipes') is None)\n"
    )
    done = subprocess.run([str(python), "-c", code], capture_output=True, text=True, cwd=tmp_path)
    assert done.returncode == 0, done.stderr[-3000:]
    where, facts = done.stdout.splitlines()
    assert Path(where).is_relative_to(site), where  # the installed copy, not the checkout
    assert facts.split() == [metadata.version("dial-trl"), "True", "True"]


# --- the two locks: the newest stack tools/run.sh installs and the lowest one CI's second lane installs ----------

LOCKS = {"newest": ROOT / "requirements.lock", "lowest": ROOT / "requirements-lowest.lock"}


def read_lock(path: Path) -> dict[str, str]:
    """Distribution name (normalised) -> pinned version, from a ``uv pip compile`` output."""
    pins = {}
    for line in path.read_text().splitlines():
        m = re.match(r"^([A-Za-z0-9][A-Za-z0-9._-]*)==([^\s;]+)", line)
        if m:
            pins[normalise(m.group(1))] = m.group(2)
    return pins


@functools.cache
def declared_requirements() -> dict[str, list]:
    """pyproject.toml's requirements: "" for the base dependencies, else the extra's name."""
    import tomllib

    from packaging.requirements import Requirement

    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    out = {"": [Requirement(r) for r in project["dependencies"]]}
    for extra, reqs in project["optional-dependencies"].items():
        out[extra] = [Requirement(r) for r in reqs]
    return out


def bounds(req) -> tuple[str | None, str | None]:
    lower = [s.version for s in req.specifier if s.operator == ">="]
    upper = [s.version for s in req.specifier if s.operator == "<"]
    return (lower[0] if lower else None), (upper[0] if upper else None)


def test_every_declared_requirement_is_bounded_on_both_sides():
    unbounded = [
        f"{extra or 'base'}: {req}"
        for extra, reqs in declared_requirements().items()
        for req in reqs
        if None in bounds(req)
    ]
    assert not unbounded, unbounded


@pytest.mark.parametrize("lock", sorted(LOCKS))
def test_each_lock_lies_inside_the_declared_ranges(lock):
    pins = read_lock(LOCKS[lock])
    # the lowest stack predates LeRobot 0.7, whose training extra is the only one that needs it
    extras = [e for e in declared_requirements() if not (lock == "lowest" and e == "lerobot-training")]
    outside = []
    for extra in extras:
        for req in declared_requirements()[extra]:
            version = pins.get(normalise(req.name))
            assert version is not None, f"{req.name} ({extra or 'base'}) is not in {LOCKS[lock].name}"
            if not req.specifier.contains(version, prereleases=True):
                outside.append(f"{req.name}=={version} not in {req.specifier}")
    assert not outside, outside


def test_the_lowest_lock_pins_every_base_dependency_at_its_lower_bound():
    """The lower bounds are what the lowest lane tested: each base dependency's pin there, cut to as many parts as
    its bound has, is the bound (``torch>=2.11`` -> 2.11.x, ``highway-env>=1.12.1`` -> 1.12.1)."""
    from packaging.version import Version

    pins = read_lock(LOCKS["lowest"])
    off = []
    for req in declared_requirements()[""]:
        lower, _ = bounds(req)
        parts = len(Version(lower).release)
        if Version(pins[normalise(req.name)]).release[:parts] != Version(lower).release:
            off.append(f"{req.name}: bound {lower}, lowest lock {pins[normalise(req.name)]}")
    assert not off, off


def test_no_minor_release_newer_than_the_newest_lock_is_admitted():
    """An upper bound ``<X.Y`` (Y > 0) stops right after the newest lock's minor release X.(Y-1): nothing newer than
    what was tested is admitted (major bounds ``<X`` are for packages whose minor releases keep their API)."""
    from packaging.version import Version

    pins = read_lock(LOCKS["newest"])
    off = []
    for extra, reqs in declared_requirements().items():
        for req in reqs:
            _, upper = bounds(req)
            release = Version(upper).release
            if len(release) >= 2 and release[1] > 0:
                tested = Version(pins[normalise(req.name)]).release[:2]
                if tested != (release[0], release[1] - 1):
                    off.append(f"{req.name} ({extra or 'base'}): <{upper} but the newest lock has {tested}")
    assert not off, off


def test_the_installed_stack_is_one_of_the_locks():
    installed = {name: metadata.version(name) for name in ("torch", "torchrl", "tensordict", "lerobot", "wandb")}
    matches = [
        lock
        for lock, path in LOCKS.items()
        if all(read_lock(path)[n].split("+")[0] == v.split("+")[0] for n, v in installed.items())
    ]
    assert matches, f"the environment's {installed} is neither lock's stack"


def test_lerobot_training_extra_is_satisfied_by_the_newest_lock():
    """LeRobot 0.7's ``training`` extra (and the extras it names) installs beside dial_trl: each of its requirements
    for this platform is met by a pin of requirements.lock. Read from the installed LeRobot's own metadata, so this
    runs where the newest stack is installed."""
    from packaging.markers import default_environment
    from packaging.requirements import Requirement

    pins = read_lock(LOCKS["newest"])
    if metadata.version("lerobot") != pins["lerobot"]:
        pytest.skip("the installed LeRobot is not the newest lock's (the lowest lane)")
    reqs = [Requirement(r) for r in metadata.requires("lerobot") or []]
    wanted, todo, unmet = set(), ["training"], []
    while todo:
        extra = todo.pop()
        wanted.add(extra)
        for req in reqs:
            env = {**default_environment(), "extra": extra}
            if req.marker is None or not req.marker.evaluate(env) or "extra" not in str(req.marker):
                continue
            if normalise(req.name) == "lerobot":
                todo += [e for e in req.extras if e not in wanted]
                continue
            version = pins.get(normalise(req.name))
            if version is None or not req.specifier.contains(version, prereleases=True):
                unmet.append(f"{req} (lock: {version})")
    assert "dataset" in wanted and not unmet, unmet


def test_pip_check_finds_no_broken_requirement():
    done = subprocess.run([sys.executable, "-m", "pip", "check"], capture_output=True, text=True)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
