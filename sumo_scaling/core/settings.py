"""One definition of a setting: a config dataclass field whose metadata gives its help, unit,
bounds and, where they are not its name, its command-line flag and scenario key.

:mod:`sumo_scaling.options` builds the command line, the scenario sections, the checks and the
reference docs from these definitions.
"""

from __future__ import annotations

import dataclasses
import numbers
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from .errors import InputError


@dataclass(frozen=True)
class Setting:
    """What a user sees of a config field.

    ``low``/``high``: inclusive bounds (``above``/``below``: exclusive ones), checked on a
    number and on every item of a tuple; ``choices``: the allowed words; ``flag``: the command-line
    flag (``""``: the field's name, ``None``: scenario only); ``key``: the scenario key (``""``:
    the field's name with its group's prefix, in its group's section; ``SECTION.KEY``: in
    another section); ``negative``: a flag that sets a boolean false;
    ``rule``: the bounds in words where they need more than the bounds say; ``path``: a file
    (or files), relative to the scenario file that names it.
    """

    help: str
    unit: str = ""
    low: float | None = None
    above: float | None = None
    high: float | None = None
    below: float | None = None
    choices: tuple[str, ...] = ()
    flag: str | None = ""
    key: str = ""
    negative: str = ""
    rule: str = ""
    path: bool = False

    def bounds_text(self) -> str:
        if self.rule:
            return self.rule
        if self.choices:
            return "one of " + ", ".join(self.choices)
        if self.above is not None:
            return "positive" if self.above == 0 else f"above {self.above:g}"
        if self.low is not None and self.below is not None:
            return f"in [{self.low:g}, {self.below:g})"
        if self.low is not None and self.high is not None:
            return f"between {self.low:g} and {self.high:g}"
        if self.low is not None:
            return "non-negative" if self.low == 0 else f"at least {self.low:g}"
        if self.high is not None:
            return f"at most {self.high:g}"
        return ""

    def admits(self, value: Any) -> bool:
        if self.choices:
            return value in self.choices
        return (
            (self.low is None or value >= self.low)
            and (self.above is None or value > self.above)
            and (self.high is None or value <= self.high)
            and (self.below is None or value < self.below)
        )


def setting(default: Any, help: str, **spec: Any) -> Any:
    """A dataclass field holding ``default`` with its :class:`Setting`."""
    meta = {"setting": Setting(help, **spec)}
    if isinstance(default, (dict, list, set)):
        return field(default_factory=lambda: type(default)(default), metadata=meta)
    return field(default=default, metadata=meta)


class SettingError(InputError):
    """A bad value of one setting: ``key`` (its name with its group's prefix) and ``problem``
    (what is wrong, such as "must be at least 2, got 1")."""

    def __init__(self, key: str, problem: str):
        super().__init__(f"{key} {problem}")
        self.key, self.problem = key, problem


def settings_of(cls: type) -> list[tuple[dataclasses.Field, Setting]]:
    """The fields of ``cls`` that are settings, in order."""
    return [(f, f.metadata["setting"]) for f in dataclasses.fields(cls) if "setting" in f.metadata]


def kind_of(f: dataclasses.Field) -> str:
    """``int``, ``float``, ``str``, ``bool``, ``optional float``, ``floats``, ``words``,
    ``pairs``: how a field's value is written and read."""
    t = str(f.type).replace(" ", "")
    kinds = {
        "int": "int",
        "float": "float",
        "str": "str",
        "bool": "bool",
        "float|None": "optional float",
        "tuple[float,...]": "floats",
        "tuple[int,...]": "ints",
        "tuple[str,...]": "words",
        "Mapping[str,str]": "pairs",
    }
    if t not in kinds:
        raise TypeError(f"setting {f.name} has a type settings do not read: {f.type}")
    return kinds[t]


def _problem(value: Any, kind: str, spec: Setting) -> str:
    """What ``value`` must be, if it is not (``""``: it is fine)."""
    if kind == "str":
        if not isinstance(value, str):
            return "text"
    elif not isinstance(value, numbers.Real) or isinstance(value, bool) or value != value:
        return "a number"
    elif kind == "int" and value != int(value):
        return "a whole number"
    return "" if spec.admits(value) else spec.bounds_text()


_ITEM = {"floats": "float", "ints": "int", "words": "str", "optional float": "float"}


def check_settings(obj: Any, prefix: str = "") -> None:
    """Check the type and bounds of every setting of the dataclass ``obj``; raises
    :class:`SettingError` naming the first bad one."""
    for f, spec in settings_of(type(obj)):
        key, value, kind = prefix + f.name, getattr(obj, f.name), kind_of(f)
        if kind in ("floats", "ints", "words"):
            items = list(value) if isinstance(value, (tuple, list)) else [value]
            if not items:
                raise SettingError(key, "must hold at least one value, got []")
            for item in items:
                problem = _problem(item, _ITEM[kind], spec)
                if problem:
                    raise SettingError(key, f"values must each be {problem}, got {items}")
        elif kind == "pairs":
            if not isinstance(value, Mapping):
                raise SettingError(key, f"must be a table of names, got {value!r}")
        elif kind == "bool":
            if not isinstance(value, bool):
                raise SettingError(key, f"must be true or false, got {value!r}")
        elif not (kind == "optional float" and value is None):
            problem = _problem(value, _ITEM.get(kind, kind), spec)
            if problem:
                raise SettingError(key, f"must be {problem}, got {value!r}")
