"""The parameter machinery: a field's unit, range and help, and the checks on a value.

:func:`param` declares a schema field (default, description, unit, bounds,
choices); :class:`ParamSpec` is what the node declares as a ROS parameter and
the replay and the YAML files read; :func:`check_value` is the one check every
value passes, whatever its source (file, command line, ``ros2 param set``).
"""

from __future__ import annotations

import dataclasses
import math
import reprlib
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from ..errors import FalmError

NODE_NAME = "falm_monitor"

# An echoed value is cut short: a YAML file with anchors can expand to gigabytes
_REPR = reprlib.Repr()
_REPR.maxstring = _REPR.maxother = 40
_REPR.maxlist = _REPR.maxtuple = _REPR.maxdict = 6
_REPR.maxlevel = 2
_INF_WORDS = {"inf": math.inf, "+inf": math.inf, ".inf": math.inf, "infinity": math.inf,
              "-inf": -math.inf, "-.inf": -math.inf, "-infinity": -math.inf}


def shown(value: Any, limit: int = 60) -> str:
    """Return a value as an error message shows it: its repr, a few dozen characters."""
    text = _REPR.repr(value)  # bounded work: reprlib stops at a depth and a length
    return text if len(text) <= limit else text[:limit - 3] + "..."


class ConfigError(FalmError, ValueError):
    """A parameter has a bad value or a configuration file cannot be used.

    The message names the parameter (or file) and says what is wrong, on one line.
    """


def param(
    default: Any,
    description: str,
    *,
    unit: str = "",
    lo: float | None = None,
    hi: float | None = None,
    lo_open: bool = False,
    choices: Sequence[str] | None = None,
    read_only: bool = False,
    item: type | None = None,
) -> Any:
    """Declare one schema field: default, unit, range and description.

    ``lo``/``hi`` bound numbers (``lo_open`` excludes ``lo`` itself); a number
    must be finite unless the bound on that side is explicitly infinite
    (``hi=math.inf``: inf is a meaningful value, e.g. a latched alarm's
    ``clear_s``). ``choices`` lists the allowed strings; ``item`` is the
    element type of a list field; ``read_only`` marks parameters that need a
    restart of the node to change.
    """
    meta = {
        "description": description,
        "unit": unit,
        "lo": lo,
        "hi": hi,
        "lo_open": lo_open,
        "choices": tuple(choices) if choices else None,
        "read_only": read_only,
        "item": item,
    }
    if isinstance(default, list):
        return field(default_factory=lambda: list(default), metadata=meta)
    return field(default=default, metadata=meta)


@dataclass(frozen=True)
class ParamSpec:
    """What the node, the replay's options and the docs need of one parameter."""

    name: str
    default: Any
    type: type
    description: str
    unit: str
    lo: float | None
    hi: float | None
    lo_open: bool
    choices: tuple[str, ...] | None
    read_only: bool
    item: type | None

    def describe(self, limits_only: bool = False) -> str:
        """One line: description, unit and range, as shown in ``--help`` and ROS.

        ``limits_only``: the unit, choices and range without the description (what
        a refusal needs, kept short).
        """
        parts = [] if limits_only else [self.description]
        if self.unit:
            parts.append(f"[{self.unit}]")
        if self.choices:
            parts.append("one of " + ", ".join(self.choices))
        if self.lo is not None or self.hi is not None:
            lo = "-inf" if self.lo is None else f"{self.lo:g}"
            hi = "inf" if self.hi is None else f"{self.hi:g}"
            parts.append(f"range {'(' if self.lo_open else '['}{lo}, {hi}]")
        return " ".join(parts)


def _check_number(spec: ParamSpec, value: Any) -> float | int:
    """Coerce a number (never a bool; text only as an infinity word) and check its range."""
    kind = "an integer" if spec.type is int else "a number"
    if isinstance(value, bool):  # YAML true is not 1.0
        raise ConfigError(f"parameter '{spec.name}': expected {kind}, got {shown(value)}")
    if isinstance(value, str):
        # text is not a number (YAML '5' is a string); the one exception is an
        # infinity word, which `ros2 param set` and some YAML writers produce
        word = value.strip().lower()
        if word not in _INF_WORDS or spec.type is int:
            raise ConfigError(f"parameter '{spec.name}': expected {kind}, got the text "
                              f"{shown(value)} (write numbers without quotes)")
        value = _INF_WORDS[word]
    if not isinstance(value, (int, float)):
        try:
            value = float(value)  # numpy scalars and the like
        except (TypeError, ValueError, OverflowError):
            raise ConfigError(
                f"parameter '{spec.name}': expected {kind}, got {shown(value)}") from None
    if spec.type is int:
        if isinstance(value, float) and not value.is_integer():
            raise ConfigError(f"parameter '{spec.name}': expected an integer, "
                              f"got {shown(value)}")
        value = int(value)
    else:
        try:
            value = float(value)
        except OverflowError:  # an integer beyond float
            value = math.inf if value > 0 else -math.inf
    if isinstance(value, float) and math.isnan(value):
        raise ConfigError(f"parameter '{spec.name}': NaN is not a valid value")
    if isinstance(value, float) and math.isinf(value):
        bound = spec.hi if value > 0 else spec.lo
        if bound != value:
            raise ConfigError(f"parameter '{spec.name}' = {value!r} must be finite: "
                              f"{spec.describe(limits_only=True)}")
    low = spec.lo is not None and (value < spec.lo or (spec.lo_open and value == spec.lo))
    if low or (spec.hi is not None and value > spec.hi):
        raise ConfigError(
            f"parameter '{spec.name}' = {shown(value)} is out of range: "
            f"{spec.describe(limits_only=True)}"
        )
    return value


def check_value(spec: ParamSpec, value: Any) -> Any:
    """Coerce ``value`` to the parameter's type and check its range.

    Raises:
        ConfigError: naming the parameter, on a wrong type or an out-of-range value.
    """
    if spec.type is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "false"):
            return value.lower() == "true"
        raise ConfigError(f"parameter '{spec.name}': expected true or false, "
                          f"got {shown(value)}")
    if spec.type is str:
        if not isinstance(value, str):
            raise ConfigError(f"parameter '{spec.name}': expected a string, got {shown(value)}")
        if spec.choices and value not in spec.choices:
            raise ConfigError(f"parameter '{spec.name}' = {shown(value)}: expected one of "
                              f"{', '.join(spec.choices)}")
        return value
    if spec.type is list:
        if isinstance(value, (str, bytes)) or not isinstance(value, Sequence):
            raise ConfigError(f"parameter '{spec.name}': expected a list, got {shown(value)}")
        if len(value) > 10_000:
            raise ConfigError(f"parameter '{spec.name}': a list of {len(value)} values is "
                              "too long")
        out = []
        for v in value:
            if spec.item is str:
                if not isinstance(v, str):
                    raise ConfigError(f"parameter '{spec.name}': expected strings, "
                                      f"got {shown(v)}")
                if spec.choices and v not in spec.choices:
                    raise ConfigError(f"parameter '{spec.name}': {shown(v)} is not one of "
                                      f"{', '.join(spec.choices)}")
                out.append(v)
            else:
                sub = dataclasses.replace(spec, type=spec.item or float)
                out.append(_check_number(sub, v))
        return out
    return _check_number(spec, value)


def specs_of(cls: type) -> list[ParamSpec]:
    specs = []
    for f in dataclasses.fields(cls):
        if not f.metadata:
            continue
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        typ = type(default)
        specs.append(
            ParamSpec(
                name=f.name,
                default=default,
                type=typ,
                description=f.metadata["description"],
                unit=f.metadata["unit"],
                lo=f.metadata["lo"],
                hi=f.metadata["hi"],
                lo_open=f.metadata["lo_open"],
                choices=f.metadata["choices"],
                read_only=f.metadata["read_only"],
                item=f.metadata["item"],
            )
        )
    return specs


class Validated:
    """Mixin: validate every schema field after construction."""

    def __post_init__(self) -> None:
        for spec in specs_of(type(self)):
            object.__setattr__(self, spec.name, check_value(spec, getattr(self, spec.name)))
        self._check_relations()

    def _check_relations(self) -> None:
        """Constraints between parameters; overridden where there are some."""


