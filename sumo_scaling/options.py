"""Every setting's command-line flag and scenario key, from its one definition in the config
dataclasses (:mod:`sumo_scaling.core.settings`): the flags of each command, the values they give,
the scenario sections, and the reference docs."""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from .core.errors import InputError
from .core.settings import Setting, SettingError, kind_of, settings_of


@dataclass(frozen=True)
class Group:
    """The settings of one config class, at ``path`` in the scenario (attribute names), in the
    scenario ``section``, their keys and flags with ``prefix``."""

    cls: type
    path: tuple[str, ...]
    section: str
    prefix: str = ""


@dataclass(frozen=True)
class Option:
    """One setting where a user meets it."""

    group: Group
    name: str
    spec: Setting
    field: dataclasses.Field

    @property
    def kind(self) -> str:
        return kind_of(self.field)

    @property
    def key(self) -> str:
        """Its key in the config object at the top of its path (as :class:`SettingError`s
        name it)."""
        return self.group.prefix + self.name

    @property
    def dest(self) -> str:
        return ".".join((*self.group.path, self.name))

    @property
    def flag(self) -> str | None:
        if self.spec.flag is None:
            return None
        return "--" + (self.spec.flag or self.key).replace("_", "-")

    @property
    def scenario_key(self) -> tuple[str, str]:
        """``(section, key)`` in a scenario file."""
        section, _, key = (self.spec.key or self.key).rpartition(".")
        return section or self.group.section, key

    @property
    def default(self) -> Any:
        f = self.field
        return f.default_factory() if f.default is dataclasses.MISSING else f.default

    def where(self, source: str | None) -> str:
        """How a message names it: its flag (``source`` None) or the scenario file's key."""
        if source is None and self.flag:
            return self.flag
        section, key = self.scenario_key
        return f"{source}: [{section}] {key}" if source else f"[{section}] {key}"


def options_of(groups: Iterable[Group]) -> list[Option]:
    return [Option(g, f.name, spec, f) for g in groups for f, spec in settings_of(g.cls)]


# -- values -------------------------------------------------------------------------------------


def _number(text: str, kind: str) -> float | int:
    value = float(text)
    if kind == "int":
        if not value == int(value):
            raise ValueError(text)
        return int(value)
    return value


def parse_text(option: Option, text: str) -> Any:
    """A flag's text as the setting's value; raises InputError naming the flag."""
    kind = option.kind
    try:
        if kind in ("int", "float"):
            return _number(text, kind)
        if kind == "optional float":
            return None if text.lower() == "none" else float(text)
        if kind in ("floats", "ints"):
            return tuple(_number(v, kind[:-1]) for v in text.split(",") if v.strip())
        if kind == "words":
            return tuple(v.strip() for v in text.split(",") if v.strip())
        if kind == "pairs":
            return _pairs(text, option.flag)
    except ValueError:
        raise InputError(f"{option.flag} expects {_kind_text(kind)}, got {text!r}") from None
    return text


def _pairs(text: str, flag: str | None) -> dict[str, str]:
    out = {}
    for item in filter(None, text.split(",")):
        key, sep, value = item.partition("=")
        if not sep or not key.strip() or not value.strip():
            raise InputError(f"{flag} expects KEY=VALUE[,...], got {item!r}")
        out[key.strip()] = value.strip()
    return out


def _kind_text(kind: str) -> str:
    return {
        "int": "a whole number",
        "float": "a number",
        "optional float": "a number or none",
        "floats": "numbers N,N,...",
        "ints": "whole numbers N,N,...",
        "words": "names A,B,...",
        "pairs": "KEY=VALUE[,...]",
        "bool": "true or false",
        "str": "text",
    }[kind]


def from_toml(option: Option, value: Any) -> Any:
    """A scenario value as the setting's value (lists as tuples, ``"a,b"`` as a list); type and
    bounds are checked with the config."""
    kind = option.kind
    if kind in ("floats", "ints", "words"):
        if isinstance(value, str):
            value = [v.strip() for v in value.split(",") if v.strip()]
        return tuple(value) if isinstance(value, list) else (value,)
    if kind == "optional float" and isinstance(value, str) and value.lower() == "none":
        return None
    if kind == "str" and isinstance(value, (int, float)) and not isinstance(value, bool):
        return str(value)  # such as speed_correction = 1.2, "auto" or a factor
    if (
        kind in ("float", "optional float")
        and isinstance(value, int)
        and not isinstance(value, bool)
    ):
        return float(value)
    return value


def to_toml(value: Any) -> str:
    """A value as TOML."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, int):
        return str(value)
    if isinstance(value, str):
        return json.dumps(value, ensure_ascii=False)  # its escapes are TOML's too
    if isinstance(value, Mapping):
        if not value:
            return "{}"
        return "{ " + ", ".join(f"{k} = {to_toml(v)}" for k, v in value.items()) + " }"
    return "[" + ", ".join(to_toml(v) for v in value) + "]"


# -- command line -------------------------------------------------------------------------------


def add_flags(
    parser: argparse.ArgumentParser, options: Sequence[Option], required: set[str] = frozenset()
) -> None:
    """The options' flags on ``parser`` (``required``: the dests that must be given); values
    stay text (see :func:`values_from_args`), so that a bad one is reported as one line naming
    its flag."""
    for o in options:
        if o.flag is None:
            continue
        text = (o.spec.help + (f" [{o.spec.unit}]" if o.spec.unit else "")).replace("%", "%%")
        default = o.default
        if o.kind == "bool":
            if o.spec.negative:
                mode = parser.add_mutually_exclusive_group()
                mode.add_argument(
                    o.flag,
                    dest=o.dest,
                    action="store_true",
                    default=None,
                    help=f"{text} (the default)" if default else text,
                )
                mode.add_argument(
                    "--" + o.spec.negative, dest=o.dest, action="store_false", help=f"not {o.flag}"
                )
            else:
                parser.add_argument(
                    o.flag, dest=o.dest, action="store_true", default=None, help=text
                )
            continue
        if o.spec.choices and o.kind == "str":
            text += f"; {', '.join(o.spec.choices)}"
        shown = "" if o.dest in required else shown_value(default, o.kind)
        parser.add_argument(
            o.flag,
            dest=o.dest,
            default=None,
            required=o.dest in required,
            nargs="+" if o.kind in ("words", "ints", "floats") else None,
            metavar=_metavar(o),
            help=f"{text} (default: {shown})" if shown != "" else text,
        )


def _metavar(o: Option) -> str:
    if o.spec.path:
        return "FILE"
    return {
        "int": "N",
        "float": "X",
        "optional float": "X",
        "floats": "X",
        "ints": "N",
        "words": "A",
        "pairs": "K=V,...",
    }.get(o.kind, "TEXT")


def shown_value(value: Any, kind: str) -> str:
    if value is None:
        return "none"
    if kind in ("floats", "ints", "words"):
        return ",".join(shown_value(v, "float") for v in value)
    if kind == "pairs":
        return ",".join(f"{k}={v}" for k, v in value.items())
    if isinstance(value, float):
        return "inf" if math.isinf(value) else f"{value:g}"
    return str(value).replace("%", "%%")


def values_from_args(args: argparse.Namespace, options: Sequence[Option]) -> dict[Option, Any]:
    """The settings a command line gave (flags not given are left out)."""
    out = {}
    for o in options:
        text = getattr(args, o.dest, None) if o.flag else None
        if text is None:
            continue
        if isinstance(text, list):  # several words or numbers, each may hold commas too
            text = ",".join(text)
        out[o] = text if o.kind == "bool" else parse_text(o, text)
    return out


# -- building configs from values ---------------------------------------------------------------


def with_values(root: Any, values: Mapping[Option, Any]) -> Any:
    """``root`` (the scenario) with each option's value set at its path."""
    for o, value in values.items():
        root = _set(root, (*o.group.path, o.name), value)
    return root


def _set(obj: Any, path: tuple[str, ...], value: Any) -> Any:
    if len(path) == 1:
        return dataclasses.replace(obj, **{path[0]: value})
    return dataclasses.replace(obj, **{path[0]: _set(getattr(obj, path[0]), path[1:], value)})


def value_at(root: Any, o: Option) -> Any:
    obj = root
    for name in (*o.group.path, o.name):
        obj = getattr(obj, name)
    return obj


def locate(
    error: SettingError, root: tuple[str, ...], options: Sequence[Option], source: str | None
) -> InputError:
    """The error of the config at ``root`` named as its user gave it: its flag (``source``
    None) or the scenario file and key."""
    for o in options:
        if o.group.path[: len(root)] == root and o.key == error.key:
            return InputError(f"{o.where(source)} {error.problem}")
    return InputError(f"{source}: {error}" if source else str(error))
