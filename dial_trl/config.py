"""Typed recipe configs: dataclasses whose fields carry a one-line help, presets, and command-line overrides.

Recipes define a dataclass with :func:`option` fields, a dict of presets (field overrides), and call
:func:`parse_config`. Every field becomes ``--name VALUE`` on the command line (``--flag/--no-flag`` for bools);
``--preset NAME`` applies a preset first. The resolved config is saved with :func:`save_config`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import typing
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any


def option(default: Any, help: str) -> Any:  # noqa: A002 - mirrors argparse
    """A config field with a default and a one-line help (cite the paper where the default comes from)."""
    if isinstance(default, list | dict | set):
        return dataclasses.field(default_factory=lambda: type(default)(default), metadata={"help": help})
    return dataclasses.field(default=default, metadata={"help": help})


def _parser_type(tp: Any):
    origin = typing.get_origin(tp)
    if origin in (tuple, list, Sequence):
        inner = typing.get_args(tp)[0] if typing.get_args(tp) else str
        return inner, "+"
    if origin is typing.Union or str(origin) == "<class 'types.UnionType'>":
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        return _parser_type(args[0])
    return tp, None


def parse_config(cls: type, presets: Mapping[str, Mapping[str, Any]], argv: Sequence[str] | None = None,
                 description: str = "") -> Any:
    """Build ``cls`` from ``--preset`` then per-field overrides. Unknown fields and bad values are errors."""
    hints = typing.get_type_hints(cls)
    p = argparse.ArgumentParser(description=description, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", choices=sorted(presets), default="default", help="named set of overrides")
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        name = "--" + f.name.replace("_", "-")
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc]
        helptext = f"{f.metadata.get('help', '')} (default: {default})"
        if tp is bool:
            p.add_argument(name, action=argparse.BooleanOptionalAction, default=None, help=helptext)
        else:
            typ, nargs = _parser_type(tp)
            p.add_argument(name, type=typ, nargs=nargs, default=None, help=helptext)
    args = p.parse_args(argv)
    values: dict[str, Any] = dict(presets[args.preset])
    unknown = set(values) - {f.name for f in dataclasses.fields(cls)}
    if unknown:
        raise ValueError(f"preset {args.preset!r} sets unknown fields {sorted(unknown)}")
    for f in dataclasses.fields(cls):
        v = getattr(args, f.name)
        if v is not None:
            values[f.name] = tuple(v) if isinstance(v, list) else v
    cfg = cls(**values)
    cfg.preset = args.preset  # type: ignore[attr-defined]  # not a field: kept out of the saved config
    return cfg


def config_dict(cfg: Any) -> dict[str, Any]:
    return json.loads(json.dumps(dataclasses.asdict(cfg), default=str))


def save_config(cfg: Any, path: str | Path) -> None:
    Path(path).write_text(json.dumps(config_dict(cfg), indent=1))
