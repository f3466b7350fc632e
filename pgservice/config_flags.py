"""Flags derived from fields: `train`'s from TrainConfig's, `tune`'s from SweepSpec's. One flag
per field, its type, default and help text taken from the field, so a field added to the
config (or to the spec, with a help text) is a flag.

    @with_config_flags
    def train(output: ..., **values): ...        # values: field -> given value or None

    @with_spec_flags(SweepSpec)
    def tune(space: ..., **settings): ...        # settings: field -> given value (or None)

A config flag left out is None: the YAML file's value, else the field's default, applies. A
spec flag left out is the field's default, or None where the field has none (the command
fills it in) or its metadata says `kept` (a resumed sweep keeps its own value).
"""

from __future__ import annotations

import dataclasses
import inspect
import types
import typing
from collections.abc import Callable
from typing import Any, Optional

import typer

from pgservice.engine.config import SELECTED_SETS, TrainConfig
from pgservice.errors import ConfigError

SELECTED = set().union(*SELECTED_SETS.values())  # fields whose default is the report's selected set


def _flag_type(annotation: Any) -> type:
    """The click-facing type of a field: bool, int, float or str (Literals and tuples as str)."""
    args = [a for a in typing.get_args(annotation) if a is not type(None)]
    if typing.get_origin(annotation) in (typing.Union, types.UnionType) and args:
        annotation = args[0]
    if annotation in (bool, int, float, str):
        return annotation
    return str


def _tuple_item(annotation: Any) -> type | None:
    """The item type of a tuple field (also an optional one), or None for other fields."""
    for candidate in (annotation, *typing.get_args(annotation)):
        if typing.get_origin(candidate) is tuple:
            item = typing.get_args(candidate)[0] if typing.get_args(candidate) else str
            return typing.get_args(item)[0] if typing.get_origin(item) is typing.Annotated else item
    return None


def flag_name(field: str) -> str:
    return "--" + field.replace("_", "-")


def field_help(field: str) -> str:
    """A config field's help text with its default in brackets (also for other commands' flags)."""
    return _help(field, TrainConfig.model_fields[field])


def _help(field: str, info) -> str:
    text = info.description or field
    annotation = info.annotation
    if typing.get_origin(annotation) is typing.Literal:
        text += f" ({' | '.join(map(str, typing.get_args(annotation)))})"
    if _tuple_item(annotation) is not None:
        text += f" (comma-separated, e.g. {'64,64' if _tuple_item(annotation) is int else '0.5,1'})"
    if info.default is None and field not in SELECTED:
        return text  # its description says where the value comes from
    if info.default is None:
        default = "the env's preset, else the report's selected set for the algo"
    elif isinstance(info.default, bool):
        default = "on" if info.default else "off"
    elif isinstance(info.default, tuple):
        default = ",".join(map(str, info.default))
    else:
        default = info.default
    return f"{text} [{default}]"


def config_parameters() -> list[inspect.Parameter]:
    params = []
    for field, info in TrainConfig.model_fields.items():
        kind = _flag_type(info.annotation)
        flag = flag_name(field)
        decls = [f"{flag}/--no-{flag[2:]}"] if kind is bool else [flag]
        option = typer.Option(None, *decls, help=_help(field, info), show_default=False)
        params.append(inspect.Parameter(field, inspect.Parameter.KEYWORD_ONLY, default=option,
                                        annotation=Optional[kind]))
    return params


def spec_parameters(spec: type) -> list[inspect.Parameter]:
    """One option per field of the dataclass spec whose metadata holds a help text (and its
    low, envvar, kept and flag_type: orchestration/spec.py's `flag`)."""
    hints = typing.get_type_hints(spec)
    params = []
    for info in dataclasses.fields(spec):
        meta = info.metadata
        if "help" not in meta:
            continue
        kind = meta.get("flag_type") or _flag_type(hints[info.name])
        default = None if info.default is dataclasses.MISSING or meta.get("kept") else info.default
        flag = flag_name(info.name)
        decls = [f"{flag}/--no-{flag[2:]}"] if kind is bool else [flag]
        option = typer.Option(default, *decls, help=meta["help"], envvar=meta.get("envvar"))
        params.append(inspect.Parameter(info.name, inspect.Parameter.KEYWORD_ONLY, default=option,
                                        annotation=Optional[kind] if default is None else kind))
    return params


def _with_parameters(command: Callable[..., Any], derived: list[inspect.Parameter]) -> Callable[..., Any]:
    """command, which takes **values, with the derived options (listed before its own)."""
    own = [p for p in inspect.signature(command).parameters.values() if p.kind is not inspect.Parameter.VAR_KEYWORD]
    hints = typing.get_type_hints(command)
    own = [p.replace(annotation=hints.get(p.name, p.annotation), kind=inspect.Parameter.KEYWORD_ONLY) for p in own]
    command.__signature__ = inspect.Signature([*derived, *own])
    command.__annotations__ = {}
    return command


def with_config_flags(command: Callable[..., Any]) -> Callable[..., Any]:
    """Give a command taking **values one option per TrainConfig field."""
    return _with_parameters(command, config_parameters())


def with_spec_flags(spec: type) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """Give a command taking **settings one option per flag field of the dataclass spec (spec_parameters)."""
    return lambda command: _with_parameters(command, spec_parameters(spec))


def config_values(values: dict[str, Any]) -> dict[str, Any]:
    """The config fields given on the command line (None = not given), parsed where a flag is text."""
    out = {}
    for field, value in values.items():
        if field not in TrainConfig.model_fields or value is None:
            continue
        item = _tuple_item(TrainConfig.model_fields[field].annotation)
        if item is not None:
            kind = "integers" if item is int else "numbers"
            try:
                value = tuple((int if item is int else float)(part) for part in str(value).split(",") if part.strip())
            except ValueError:
                raise ConfigError(f"{flag_name(field)}: expected comma-separated {kind} (got {value!r})") from None
        out[field] = value
    return out
