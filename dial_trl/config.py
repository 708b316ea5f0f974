"""Typed recipe configs: dataclasses whose fields carry a one-line help, presets, and command-line overrides.

Recipes define a dataclass with :func:`option` fields, a dict of presets (field overrides), and call
:func:`parse_config`. Every field becomes ``--name VALUE`` on the command line (``--flag/--no-flag`` for bools);
``--preset NAME`` applies a preset first. The resolved config is saved with :func:`save_config`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import typing
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from dial_trl.threads import DEFAULT_THREADS


def option(default: Any, help: str, *, ge: float | None = None, gt: float | None = None,  # noqa: A002
           le: float | None = None, choices: Sequence[Any] | None = None) -> Any:
    """A config field with a default, a one-line help (cite the paper where the default comes from) and its
    valid range: ``ge`` / ``gt`` / ``le`` bounds for numbers, ``choices`` for an enumeration. Float fields must
    also be finite. :func:`validate_config` checks them (``parse_config`` does, before a recipe starts)."""
    meta = {"help": help, "ge": ge, "gt": gt, "le": le, "choices": tuple(choices) if choices is not None else None}
    if isinstance(default, list | dict | set):
        return dataclasses.field(default_factory=lambda: type(default)(default), metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


class ConfigError(ValueError):
    """A config field has a value outside its documented range or choices."""


def field_problem(name: str, value: Any, meta: Mapping[str, Any]) -> str | None:
    """Why ``value`` is not valid for the field (None when it is)."""
    flag = "--" + name.replace("_", "-")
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
    """Check every field against its :func:`option` range/choices, then the dataclass's own cross-field
    ``check()`` if it has one (returning a list of problems). Raises :class:`ConfigError` listing all of them."""
    problems = []
    for f in dataclasses.fields(cfg):
        p = field_problem(f.name, getattr(cfg, f.name), f.metadata)
        if p:
            problems.append(p)
    if not problems and hasattr(cfg, "check"):
        problems += list(cfg.check())
    if problems:
        raise ConfigError("invalid config: " + "; ".join(problems))
    return cfg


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
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--preset", choices=sorted(presets), default="default")
    chosen = pre.parse_known_args(argv)[0].preset  # so that --help shows what the preset sets
    p = argparse.ArgumentParser(description=description, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", choices=sorted(presets), default="default",
                   help=f"named set of overrides: {', '.join(sorted(presets))} (defaults below: preset {chosen!r})")
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        name = "--" + f.name.replace("_", "-")
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc]
        if f.name in presets.get(chosen, {}):
            helptext = f"{f.metadata.get('help', '')} (default: {presets[chosen][f.name]}, set by the preset)"
        else:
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
    try:
        validate_config(cfg)
    except ConfigError as err:
        p.error(str(err))  # one line and exit status 2, before anything is written
    cfg.preset = args.preset  # type: ignore[attr-defined]  # not a field: kept out of the saved config
    return cfg


def config_dict(cfg: Any) -> dict[str, Any]:
    return json.loads(json.dumps(dataclasses.asdict(cfg), default=str))


def save_config(cfg: Any, path: str | Path) -> None:
    """Write the resolved config atomically (a kill mid-write leaves the previous file intact)."""
    from dial_trl.run_dir import atomic_write_text

    atomic_write_text(path, json.dumps(config_dict(cfg), indent=1))


@dataclasses.dataclass
class RunOptions:
    """How a recipe runs and logs, shared by every recipe config (subclass it): none of these fields changes what
    a run computes, so all of them may change on a resume (:data:`RUN_OPTION_FIELDS`)."""

    threads: int = option(DEFAULT_THREADS, "torch intra-op CPU threads; idle OpenMP threads sleep "
                                           "(OMP_WAIT_POLICY=PASSIVE), see dial_trl/threads.py", ge=1)
    wandb: bool = option(True, "log to W&B: offline unless WANDB_MODE=online (WANDB_MODE=disabled turns it off)")
    wandb_project: str = option("dial_trl", "W&B project")
    wandb_entity: str = option("", "W&B entity (team or user; default: yours)")
    wandb_group: str = option("", "W&B group (e.g. one per sweep)")
    wandb_tags: tuple[str, ...] = option((), "W&B tags")

    def logger_kwargs(self) -> dict[str, Any]:
        """Keyword arguments of :class:`dial_trl.training.MetricLogger` from these options."""
        return {"use_wandb": self.wandb, "project": self.wandb_project, "entity": self.wandb_entity,
                "group": self.wandb_group, "tags": self.wandb_tags}


#: The :class:`RunOptions` fields (all safe to change with ``--resume-override``).
RUN_OPTION_FIELDS: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(RunOptions))
