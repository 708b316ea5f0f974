"""Typed recipe configs on draccus (LeRobot's convention): nested dataclasses, YAML/JSON config files, presets.

A recipe config is a dataclass of *groups* (``run``, ``data``, ``model``, ``loss``, ``optim``, ``eval``, ...), each
a dataclass of :func:`option` fields that carry a one-line help (citing the paper where a default comes from) and
their valid range. On the command line every leaf is ``--group.field VALUE`` (values are YAML: ``--run.wandb
false``, ``--run.wandb_tags '[a, b]'``), and:

- ``--preset NAME`` starts from ``<presets_dir>/NAME.yaml`` (a partial config: only what the preset changes);
  ``--help`` with a preset shows the preset's values as the defaults;
- ``--config_path FILE`` starts from a YAML/JSON file instead, e.g. a run's saved ``config.json``, which holds the
  fully resolved config (with the preset it came from), so ``--config_path runs/x/config.json`` reproduces it.
  A file is read as a person wrote it: a field it lacks takes today's default. So a ``config.json`` written
  before a field existed reproduces its run only if that field's default has not changed since; the recipe
  config's ``LEGACY_DEFAULTS`` lists the fields whose default did (name them on the command line). Resumes and the
  report driver read a run's own config with :func:`saved_config`, which fills those in as the run ran.

Values given on the command line override the file. :func:`parse_config` then checks every range
(:func:`validate_config`) and exits with one line (status 2) before a recipe writes anything.

The tools (``tools/*.py``) parse theirs the same way, from a flat config (``--num_steps 3``; groups where options
belong together, ``--launcher.parts_per_job``): a boolean named alone means true (``--quick``), an
``option(..., required=True)`` is an input the command must give, and argparse's dash spelling (``--num-steps``) is
refused naming the underscore one.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import math
import re
import sys
import typing
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

from dial_trl.runtime.distributed import DEFAULT_TIMEOUT_S, DEVICES
from dial_trl.runtime.threads import env_threads

#: The top-level field that records which preset a config came from (a label: never compared on resume).
PRESET_FIELD = "preset"


def option(
    default: Any,
    help: str,
    *,
    ge: float | None = None,
    gt: float | None = None,  # noqa: A002
    le: float | None = None,
    choices: Sequence[Any] | None = None,
    required: bool = False,
) -> Any:
    """A config field with a default, a one-line help and its valid range: ``ge`` / ``gt`` / ``le`` bounds for
    numbers, ``choices`` for an enumeration. Float fields must also be finite. A ``required`` field (a tool's
    inputs) must be given a value other than its empty default. :func:`validate_config` checks them; the help
    reaches ``--help`` through draccus's ``custom_args``."""
    shown = f"{help} (choices: {', '.join(map(str, choices))})" if choices is not None else help
    shown = f"{shown} (required)" if required else shown
    meta = {
        "help": help,
        "required": required,
        "ge": ge,
        "gt": gt,
        "le": le,
        "choices": tuple(choices) if choices is not None else None,
        "custom_args": {"help": shown.replace("%", "%%")},
    }
    if isinstance(default, list | dict | set):
        return dataclasses.field(default_factory=lambda: type(default)(default), metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def group(cls: type, help: str = "") -> Any:  # noqa: A002
    """A nested config group (a dataclass field built from ``cls``'s defaults)."""
    return dataclasses.field(default_factory=cls, metadata={"help": help})


class ConfigError(ValueError):
    """A config has a value outside its documented range or choices, or cannot be read."""


def leaves(cfg: Any, prefix: str = "") -> Iterator[tuple[str, Any, Mapping[str, Any]]]:
    """``(dotted name, value, field metadata)`` of every leaf field of a (nested) config dataclass."""
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        name = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(value):
            yield from leaves(value, name + ".")
        else:
            yield name, value, f.metadata


def field_problem(name: str, value: Any, meta: Mapping[str, Any]) -> str | None:
    """Why ``value`` is not valid for the field ``name`` (dotted; None when it is valid)."""
    flag = "--" + name
    if meta.get("required") and value in (None, "", (), []):
        return f"{flag} is required"
    values = value if isinstance(value, tuple | list) else (value,)
    for v in values:
        if isinstance(v, float) and not math.isfinite(v):
            return f"{flag} {v}: must be a finite number"
        if isinstance(v, int | float) and not isinstance(v, bool):
            if meta.get("ge") is not None and v < meta["ge"]:
                return f"{flag} {v}: must be >= {meta['ge']}"
            if meta.get("gt") is not None and v <= meta["gt"]:
                return f"{flag} {v}: must be > {meta['gt']}"
            if meta.get("le") is not None and v > meta["le"]:
                return f"{flag} {v}: must be <= {meta['le']}"
        if meta.get("choices") is not None and v not in meta["choices"]:
            return f"{flag} {v!r}: must be one of {', '.join(map(str, meta['choices']))}"
    return None


def validate_config(cfg: Any) -> Any:
    """Check every leaf against its :func:`option` range/choices, then each dataclass's own cross-field
    ``check()`` (returning a list of problems) if it has one. Raises :class:`ConfigError` listing all of them."""
    problems = [p for name, v, meta in leaves(cfg) if (p := field_problem(name, v, meta))]
    if not problems:
        problems += _checks(cfg)
    if problems:
        raise ConfigError("invalid config: " + "; ".join(problems))
    return cfg


def _checks(cfg: Any) -> list[str]:
    out = [
        p for f in dataclasses.fields(cfg) if dataclasses.is_dataclass(v := getattr(cfg, f.name)) for p in _checks(v)
    ]
    return out + (list(cfg.check()) if hasattr(cfg, "check") else [])


def config_dict(cfg: Any) -> dict[str, Any]:
    """The config as nested plain JSON types (tuples become lists), as saved in ``config.json``."""
    import draccus

    return json.loads(json.dumps(draccus.encode(cfg), default=str))


def flat_config(cfg_or_dict: Any) -> dict[str, Any]:
    """``{dotted name: value}`` of a config or of its :func:`config_dict` (what a resume compares). Of a config,
    the groups are its nested dataclasses: a field whose value is a mapping (e.g. backbone overrides) is one leaf."""
    is_config = dataclasses.is_dataclass(cfg_or_dict)
    d = config_dict(cfg_or_dict) if is_config else cfg_or_dict
    out: dict[str, Any] = {}

    def walk(node: Mapping[str, Any], obj: Any, prefix: str) -> None:
        for k, v in node.items():
            sub = getattr(obj, k, None) if obj is not None else None
            group = dataclasses.is_dataclass(sub) if is_config else isinstance(v, Mapping)
            if group and isinstance(v, Mapping):
                walk(v, sub, f"{prefix}{k}.")
            else:
                out[f"{prefix}{k}"] = v

    walk(d, cfg_or_dict if is_config else None, "")
    return out


def save_config(cfg: Any, path: str | Path) -> None:
    """Write the resolved config as JSON, atomically (a kill mid-write leaves the previous file intact).
    JSON is YAML, so the file is a valid ``--config_path``."""
    from dial_trl.files import atomic_write_text

    atomic_write_text(path, json.dumps(config_dict(cfg), indent=1))


def config_from_dict(cls: type, data: Mapping[str, Any]) -> Any:
    """Decode a nested dict (a config file, a preset) into ``cls``; fields missing from ``data`` take today's
    defaults (a run's saved config goes through :func:`saved_config`, which reads them as the run ran). Raises
    :class:`ConfigError` for a flat config of an older dial_trl or a field ``cls`` does not have."""
    import draccus

    groups = [
        f.name
        for f in dataclasses.fields(cls)
        if dataclasses.is_dataclass(f.default_factory)
        if f.default_factory is not dataclasses.MISSING
    ]
    top_level = {f.name for f in dataclasses.fields(cls)}
    strays = [k for k in data if k not in top_level]  # an old flat config's leaves (steps, lr, ...) at the top
    if groups and strays and not any(isinstance(data.get(g), Mapping) for g in groups):
        raise ConfigError(
            "this config is flat (written by dial_trl before configs had groups such as "
            f"{', '.join(groups[:3])}): it cannot be resumed or reloaded by this version"
        )
    try:
        return draccus.decode(cls, dict(data))
    except Exception as err:  # draccus raises its DecodingError (or a TypeError) with the field's path
        raise ConfigError(f"cannot read config: {err}") from err


#: The class attribute of a recipe config naming, for fields whose recipe default changed after they were
#: introduced, the value a saved config that lacks the field ran with (see :func:`saved_config`).
LEGACY_DEFAULTS = "LEGACY_DEFAULTS"


def saved_config(cls: type, data: Mapping[str, Any]) -> Any:
    """Decode a config a run *saved* (its ``config.json``, a checkpoint's ``config``) into ``cls``.

    A field the saved config lacks was added after the run was written, so the run ran without it. It reads as
    the value that reproduces what the run did: ``cls.LEGACY_DEFAULTS[field]`` (dotted name → value) where the
    recipe's default changed after the field was introduced, otherwise today's default (which, when the field was
    added, reproduced the earlier behaviour). Without this, a run from before the field existed would read as if
    it had trained with today's default: a resume would switch behaviour half way and a driver would reuse it for
    settings it never had. A config a person writes (``--config_path``, a preset) is read by
    :func:`config_from_dict` instead: a field left out there means today's default.
    """
    filled = copy.deepcopy(dict(data))
    for dotted, value in getattr(cls, LEGACY_DEFAULTS, {}).items():
        *groups, leaf = dotted.split(".")
        node: Any = filled
        for g in groups:
            node = node.get(g) if isinstance(node, Mapping) else None
        if isinstance(node, dict) and leaf not in node:  # only inside a group the saved config has
            node[leaf] = value
    return config_from_dict(cls, filled)


def read_config_file(path: str | Path) -> Any:
    """A YAML/JSON config file's contents; a key given twice in one mapping (YAML keeps the last silently, dropping
    what the first held) raises :class:`ConfigError`."""
    import yaml

    class StrictLoader(yaml.SafeLoader):
        pass

    def mapping(loader: yaml.SafeLoader, node: yaml.MappingNode) -> dict:
        seen: set = set()
        for key_node, _ in node.value:
            key = loader.construct_object(key_node, deep=True)
            if key in seen:
                raise ConfigError(f"{path}: duplicate key {key!r} (line {key_node.start_mark.line + 1})")
            seen.add(key)
        return loader.construct_mapping(node, deep=True)

    StrictLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, mapping)
    return yaml.load(Path(path).read_text(), Loader=StrictLoader)  # noqa: S506 (a SafeLoader subclass)


def load_config(cls: type, path: str | Path) -> Any:
    """Read a YAML/JSON config file into ``cls`` (see :func:`config_from_dict`)."""
    return config_from_dict(cls, read_config_file(path) or {})


def preset_files(presets_dir: str | Path) -> dict[str, Path]:
    """``{preset name: file}`` of the ``*.yaml`` presets in ``presets_dir``."""
    return {p.stem: p for p in sorted(Path(presets_dir).glob("*.yaml"))}


def _print_help(cls: type, shown: Any, *, prog: str, description: str, epilog: str) -> None:
    """draccus's help of ``cls`` with the values of ``shown`` (the chosen preset's or file's) as the defaults."""
    from draccus.argparsing import ArgumentParser

    parser = ArgumentParser(config_class=cls, description=description, prog=prog, epilog=epilog).parser
    values = {name: value for name, value, _ in leaves(shown)}
    groups = {name.rsplit(".", i)[0] for name in values for i in range(1, name.count(".") + 1)}
    actions = [*parser._actions, *(a for g in parser._action_groups for a in g._group_actions)]
    for action in actions:  # draccus shows the class defaults: show the preset's instead
        if action.dest in values:
            action.default = values[action.dest]
        elif action.dest in groups:
            action.help = argparse.SUPPRESS  # draccus's per-group "--run FILE" entries: not used here
    parser.print_help()


def parse_config(
    cls: type,
    argv: Sequence[str] | None = None,
    *,
    presets_dir: str | Path | None = None,
    description: str = "",
    epilog: str = "",
) -> Any:
    """Build ``cls`` from ``--preset NAME`` (default: the ``default`` preset when there is one) or ``--config_path
    FILE``, then the command line's overrides.

    Unknown fields, values of the wrong type and values outside a field's range exit with one line (status 2);
    ``--help`` prints every field with its help and the default the chosen preset (or file) gives it, then exits.
    """
    from draccus.argparsing import ArgumentParser

    argv = list(sys.argv[1:] if argv is None else argv)
    presets = preset_files(presets_dir) if presets_dir is not None else {}
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument(f"--{PRESET_FIELD}", default=None)
    pre.add_argument("--config_path", default=None)
    known = pre.parse_known_args(argv)[0]
    prog = Path(sys.argv[0]).name

    def fail(msg: str) -> None:
        argparse.ArgumentParser(prog=prog).error(msg)  # usage line, one-line message, exit status 2

    if known.preset is not None and known.config_path is not None:
        fail("give either --preset or --config_path, not both (a saved config already records its preset)")
    if presets_dir is not None and known.preset is not None and known.preset not in presets:
        fail(f"--preset {known.preset}: unknown; the presets are {', '.join(presets) or '(none)'}")
    has_preset_field = PRESET_FIELD in {f.name for f in dataclasses.fields(cls)}
    start = None  # the file the command line's values are laid over (draccus reads --config_path itself)
    if known.config_path is None:
        name = known.preset if known.preset is not None else "default"
        start = presets.get(name)
        if known.preset is None and has_preset_field and start is not None:
            argv = [*argv, f"--{PRESET_FIELD}", name]
    shown_from = start if start is not None else known.config_path
    if "-h" in argv or "--help" in argv:
        try:
            shown = load_config(cls, shown_from) if shown_from is not None else cls()
            if known.config_path is None and has_preset_field:
                setattr(shown, PRESET_FIELD, known.preset or "default")
        except (OSError, ConfigError) as err:
            fail(f"{shown_from}: {err}")
        _print_help(cls, shown, prog=prog, description=description, epilog=epilog + _presets_epilog(presets))
        raise SystemExit(0)
    argv = _bare_booleans(cls, _kind_shorthand(cls, argv))
    if (problem := _command_line_problem(cls, argv)) is not None:
        fail(problem)
    argv = _sequence_values(cls, _typed_values(cls, argv))
    if known.config_path is not None and not Path(known.config_path).is_file():
        fail(f"--config_path {known.config_path}: no such file")
    for path in (start, known.config_path):
        if path is not None:
            try:
                read_config_file(path)
            except ConfigError as err:
                fail(str(err))
            except Exception as err:  # YAML syntax
                fail(f"{path}: " + " ".join(str(err).split()))
    try:
        cfg = ArgumentParser(config_class=cls, config_path=start, exit_on_error=False, prog=prog).parse_args(argv)
    except SystemExit:
        raise
    except Exception as err:  # draccus's DecodingError / DraccusException, argparse.ArgumentError, YAML errors
        fail(" ".join(str(err).split()) or type(err).__name__)
    try:
        validate_config(cfg)
    except ConfigError as err:
        fail(str(err))
    run = getattr(cfg, "run", None)
    names = {name for name, _, _ in leaves(cfg)}
    unknown = [n for n in getattr(run, "resume_override", ()) if n not in names]
    if unknown:
        fail(f"--run.resume_override {' '.join(unknown)}: not a field of this config (fields are group.field)")
    return cfg


def _kind_shorthand(cls: type, argv: Sequence[str]) -> list[str]:
    """``--GROUP VALUE`` (or ``--GROUP=VALUE``) for a top-level group with a ``kind`` field means ``--GROUP.kind
    VALUE``: ``--launcher submitit``. (draccus would read VALUE as a config file for the group.)"""
    hints = typing.get_type_hints(cls)
    kinds = {
        f.name
        for f in dataclasses.fields(cls)
        if dataclasses.is_dataclass(hints.get(f.name)) and "kind" in {g.name for g in dataclasses.fields(hints[f.name])}
    }
    out, i = [], 0
    while i < len(argv):
        word = argv[i]
        name, eq, value = word[2:].partition("=") if word.startswith("--") else ("", "", "")
        if name in kinds and eq:
            out += [f"--{name}.kind", value]
        elif name in kinds and i + 1 < len(argv) and not argv[i + 1].startswith("-"):
            out += [f"--{name}.kind", argv[i + 1]]
            i += 1
        else:
            out.append(word)
        i += 1
    return out


def _bare_booleans(cls: type, argv: Sequence[str]) -> list[str]:
    """A boolean field named without a value (``--quick``, followed by another option or nothing) means ``--quick
    true``; ``--quick false`` and ``--quick=false`` still say false."""
    types, out = _leaf_types(cls), []
    for i, arg in enumerate(argv):
        out.append(arg)
        if arg.startswith("--") and types.get(arg[2:]) is bool and (i + 1 == len(argv) or argv[i + 1].startswith("--")):
            out.append("true")
    return out


def _leaf_types(cls: type, prefix: str = "") -> dict[str, Any]:
    """Dotted name → type of every leaf of a config class."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        tp = typing.get_type_hints(cls)[f.name]
        if dataclasses.is_dataclass(tp):
            out.update(_leaf_types(tp, f"{prefix}{f.name}."))
        else:
            out[prefix + f.name] = tp
    return out


_INTEGER = re.compile(r"^[+-]?\d+$")
_YAML_NULLS = frozenset({"~", "null", "Null", "NULL"})


def _optional(tp: Any) -> bool:
    """Whether a field's type admits None (``X | None``)."""
    return type(None) in typing.get_args(tp)


def _is_text(tp: Any) -> bool:
    """Whether a field (or a sequence's element) holds text: ``str`` or ``Path``, optional or not."""
    return bool(tp) and all(a in (str, Path) for a in (typing.get_args(tp) or (tp,)) if a is not type(None))


def _text_word(word: str, tp: Any) -> str:
    """``word`` as the YAML of the string typed, so YAML cannot read ``007`` as 7 or ``yes`` as true; the null
    of an optional field stays null."""
    return word if word.strip() in _YAML_NULLS and _optional(tp) else json.dumps(word)


def _typed_word(word: str, tp: Any) -> str | None:
    """The value ``word`` of a field of type ``tp`` as draccus must read it, or None to leave it as given:

    - an integer as a plain decimal: YAML reads ``010`` as octal 8, and an integer typed with leading zeros means
      ten (``_command_line_problem`` has already refused anything but digits);
    - text kept as typed: draccus reads every value as YAML, so ``--run.exp_name 007`` named the run ``7`` and
      ``--run.exp_name yes`` named it ``True``.
    """
    if tp is int and _INTEGER.match(word.strip()):
        return str(int(word.strip(), 10))
    if _is_text(tp):
        return _text_word(word, tp)
    return None


def _typed_values(cls: type, argv: Sequence[str]) -> list[str]:
    """``argv`` with each field's value (``--name value`` or ``--name=value``) rewritten by :func:`_typed_word`."""
    types, out = _leaf_types(cls), list(argv)
    for i, arg in enumerate(out):
        name, eq, inline = arg[2:].partition("=") if arg.startswith("--") else ("", "", "")
        tp = types.get(name)
        if eq:
            if (word := _typed_word(inline, tp)) is not None:
                out[i] = f"--{name}={word}"
        elif tp is not None and i + 1 < len(out) and not out[i + 1].startswith("--"):
            if (word := _typed_word(out[i + 1], tp)) is not None:
                out[i + 1] = word
    return out


def _command_line_problem(cls: type, argv: Sequence[str]) -> str | None:
    """``--preset`` or ``--config_path`` given twice (the last would silently replace the first's whole starting
    point; a field given twice follows argparse, the last wins), or an integer / number field given a value that
    is not a decimal integer / a number (YAML would read ``true`` as 1 and ``0x10`` as 16); None when there is
    none."""
    types = _leaf_types(cls)
    seen: set[str] = set()
    for i, arg in enumerate(argv):
        if not arg.startswith("--"):
            continue
        name, eq, inline = arg[2:].partition("=")
        if "-" in name and name.replace("-", "_") in types:
            return f"--{name}: unknown; options are spelled with underscores, as in --{name.replace('-', '_')}"
        if name in seen and name in (PRESET_FIELD, "config_path"):
            return f"--{name} is given twice (one starting point: give it once)"
        seen.add(name)
        tp = types.get(name)
        value = inline if eq else (argv[i + 1] if i + 1 < len(argv) else None)
        if value is None or tp is None:
            continue
        if value.strip() in _YAML_NULLS and not _optional(tp):
            return f"--{name} {value}: needs a value (YAML reads {value.strip()} as null)"
        if tp not in (int, float):
            continue
        if tp is int and not _INTEGER.match(value.strip()):
            return f"--{name} {value}: must be an integer (decimal digits)"
        if tp is float:
            try:
                float(value)
            except ValueError:
                return f"--{name} {value}: must be a number"
    return None


def _sequence_fields(cls: type, prefix: str = "") -> set[str]:
    """Dotted names of the tuple/list-typed leaves of a config class."""
    out: set[str] = set()
    for f in dataclasses.fields(cls):
        tp = typing.get_type_hints(cls)[f.name]
        if dataclasses.is_dataclass(tp):
            out |= _sequence_fields(tp, f"{prefix}{f.name}.")
        elif typing.get_origin(tp) in (tuple, list):
            out.add(prefix + f.name)
    return out


def _sequence_values(cls: type, argv: Sequence[str]) -> list[str]:
    """Let a sequence field take several words (``--data.image_keys a b``) besides a YAML list (``'[a, b]'``):
    the words become one YAML list. Without this a single word would be read as a sequence of characters."""
    import yaml

    seq, types = _sequence_fields(cls), _leaf_types(cls)
    out: list[str] = []
    i = 0
    while i < len(argv):
        arg = argv[i]
        name, eq, inline = arg[2:].partition("=") if arg.startswith("--") else ("", "", "")
        if name not in seq:
            out.append(arg)
            i += 1
            continue
        words = [inline] if eq else []
        i += 1
        while not eq and i < len(argv) and not argv[i].startswith("--"):
            words.append(argv[i])
            i += 1
        element = (typing.get_args(types[name]) or (None,))[0]
        if len(words) == 1 and words[0].lstrip().startswith("["):
            out += [f"--{name}", words[0]]
        elif _is_text(element):  # words of text stay as typed (a tag ``on`` is not true)
            out += [f"--{name}", json.dumps(words)]
        else:
            out += [f"--{name}", json.dumps([yaml.safe_load(w) for w in words])]
    return out


def _presets_epilog(presets: Mapping[str, Path]) -> str:
    if not presets:
        return ""
    return (
        "\n\npresets (--preset NAME; each file lists what it changes): "
        + ", ".join(presets)
        + f" (files in {_shown_path(next(iter(presets.values())).parent)})"
    )


def _shown_path(p: Path) -> str:
    try:
        return p.resolve().relative_to(Path.cwd().resolve()).as_posix()
    except ValueError:
        return p.as_posix()


@dataclasses.dataclass
class RunConfig:
    """Where a run writes, how it logs and resumes: nothing here changes what a run computes, except that
    --run.resume continues one (every --run option may change on a resume)."""

    exp_name: str = option("default", "run name; outputs go to runs/<recipe>/<exp_name> unless --run.dir is given")
    dir: str = option("", "explicit run directory")
    resume: bool = option(False, "continue the run in the run directory from checkpoints/last.pt")
    resume_override: tuple[str, ...] = option(
        (),
        "on --run.resume, the settings allowed to differ from the "
        "checkpoint's (dotted names; logged in config_changes.jsonl; "
        "the recipe's --help lists them)",
    )
    threads: int = option(
        env_threads(),
        "torch intra-op CPU threads (default: OMP_NUM_THREADS when set, else 2); idle OpenMP threads sleep "
        "(OMP_WAIT_POLICY=PASSIVE; dial_trl/runtime/threads.py)",
        ge=1,
    )
    device: str = option(
        "auto", "where the model runs: auto = CUDA when available; one GPU per torchrun process", choices=DEVICES
    )
    collective_timeout_s: float = option(
        DEFAULT_TIMEOUT_S, "under torchrun: seconds a collective waits for a dead or stuck rank before failing", gt=0
    )
    log_every: int = option(50, "log training metrics every N steps", ge=1)
    checkpoint_every: int = option(500, "checkpoint every N steps (and at the end, and on Ctrl-C)", ge=1)
    wandb: bool = option(True, "log to W&B: offline unless WANDB_MODE=online (WANDB_MODE=disabled turns it off)")
    wandb_project: str = option("dial_trl", "W&B project")
    wandb_entity: str = option("", "W&B entity (team or user; empty: your account's default)")
    wandb_group: str = option("", "W&B group (e.g. one per sweep)")
    wandb_tags: tuple[str, ...] = option((), "W&B tags")

    def check(self) -> list[str]:
        """``exp_name`` names a directory under ``runs/<recipe>/``: a plain name, so a run never writes outside it
        (``../../x`` once did); a directory elsewhere is ``--run.dir``."""
        name = self.exp_name
        if not isinstance(name, str) or not name.strip() or name in (".", "..") or any(c in name for c in "/\\~"):
            return [
                f"--run.exp_name {name!r}: a plain name of a directory under runs/<recipe>/ (no '/', '\\', '~', "
                "'.', '..' or empty); write elsewhere with --run.dir"
            ]
        return []

    def logger_kwargs(self) -> dict[str, Any]:
        """Keyword arguments of :class:`dial_trl.runtime.MetricLogger` from these options."""
        return {
            "use_wandb": self.wandb,
            "project": self.wandb_project,
            "entity": self.wandb_entity,
            "group": self.wandb_group,
            "tags": self.wandb_tags,
        }


#: The :class:`RunConfig` fields that may differ on a resume when named in ``--run.resume_override`` (dotted).
RUN_OPTION_FIELDS: tuple[str, ...] = tuple(
    f"run.{f.name}"
    for f in dataclasses.fields(RunConfig)
    if f.name not in ("exp_name", "dir", "resume", "resume_override")
)
