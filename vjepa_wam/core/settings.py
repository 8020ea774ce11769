"""Declared ranges of the settings, checked by one mechanism before anything is built.

Every config object (a stage module, a datamodule, a callback of ours, a dataclass of hyper-parameters, the
control and serving configs) declares, in its class attribute ``SETTINGS``, one entry per argument or field:

* :class:`Range`: a number in ``[lo, hi]`` (either end open or absent), an integer where ``integer``, finite
  always; ``optional`` admits None;
* :class:`OneOf`: one of a fixed set of values;
* :class:`Nested`: a config object whose own ``SETTINGS`` apply (``model.init_args.wam.predictor.depth``);
* :class:`Free`: no range, and the reason why (a path, a registry name checked by its registry, a mapping).

:func:`check_settings` reads the entries of a class and its bases and raises :class:`SettingError` (a
``ValueError``) on the first value outside its range, in one line that names the field, the value, the range
and the fix: ``model.init_args.wam.euler_steps 0: expected an integer >= 1 (Euler steps of the action sampler): set
model.init_args.wam.euler_steps to such a value``.  ``tests/test_settings.py`` walks every field of every config
class and asserts that each has an entry.  This module imports nothing else of ``vjepa_wam``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any


class SettingError(ValueError):
    """A setting outside its declared range (a config mistake: the console exits 2)."""


@dataclass(frozen=True)
class Range:
    """A finite number in ``[lo, hi]`` (``lo_open`` / ``hi_open``: strict bounds; None: unbounded on that side)."""

    lo: float | None = None
    hi: float | None = None
    integer: bool = False
    optional: bool = False
    lo_open: bool = False
    hi_open: bool = False
    why: str = ""

    def describe(self) -> str:
        kind = "an integer" if self.integer else "a finite number"
        bounds = []
        if self.lo is not None:
            bounds.append(f"{'>' if self.lo_open else '>='} {self.lo:g}")
        if self.hi is not None:
            bounds.append(f"{'<' if self.hi_open else '<='} {self.hi:g}")
        text = f"{kind} {' and '.join(bounds)}".rstrip() + (" (or null)" if self.optional else "")
        return f"{text} ({self.why})" if self.why else text

    def problem(self, value: Any) -> str | None:
        if value is None:
            return None if self.optional else self.describe()
        numeric = isinstance(value, (int, float)) and not isinstance(value, bool)
        if not numeric or (self.integer and not float(value).is_integer()) or not math.isfinite(value):
            return self.describe()
        below = self.lo is not None and (value <= self.lo if self.lo_open else value < self.lo)
        above = self.hi is not None and (value >= self.hi if self.hi_open else value > self.hi)
        return self.describe() if below or above else None


@dataclass(frozen=True)
class OneOf:
    """One of ``choices`` (None admitted where ``optional``)."""

    choices: tuple[Any, ...]
    optional: bool = False

    def describe(self) -> str:
        return f"one of {list(self.choices)}" + (" (or null)" if self.optional else "")

    def problem(self, value: Any) -> str | None:
        if value is None and self.optional:
            return None
        return None if value in self.choices else self.describe()


@dataclass(frozen=True)
class Nested:
    """A config object (a dataclass instance or its fields as a mapping) checked by ``cls``'s own ``SETTINGS``."""

    cls: type

    def problem(self, value: Any) -> str | None:
        return None  # checked field by field by :func:`check_settings`


@dataclass(frozen=True)
class Free:
    """No range: ``reason`` says why (and who checks the value instead)."""

    reason: str

    def problem(self, value: Any) -> str | None:
        return None


Setting = Range | OneOf | Nested | Free

# Shorthands for the common ranges.
POSITIVE_INT = Range(lo=1, integer=True)
COUNT = Range(lo=0, integer=True)
SEED = Range(lo=0, hi=2**63 - 1, integer=True, optional=True, why="a seed; null: the run's seed_everything")
FLAG = OneOf((True, False))


def declared(cls: type) -> dict[str, Setting]:
    """The ``SETTINGS`` of ``cls`` and its bases (a subclass's entry wins)."""
    out: dict[str, Setting] = {}
    for klass in reversed(cls.__mro__):
        out.update(vars(klass).get("SETTINGS", {}))
    return out


def _fields(value: Any) -> Mapping[str, Any] | None:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: getattr(value, f.name) for f in dataclasses.fields(value)}
    return value if isinstance(value, Mapping) else None


def check_settings(section: str, cls: type, values: Mapping[str, Any]) -> None:
    """Raise :class:`SettingError` for the first of ``values`` outside ``cls``'s declared range.

    ``section`` prefixes the field names in the message (``model.init_args``, ``control``); values for names
    ``cls`` does not declare are ignored (``self``, ``kwargs``).
    """
    for name, setting in declared(cls).items():
        if name not in values:
            continue
        value = values[name]
        if isinstance(setting, Nested):
            nested = _fields(value)
            if nested is not None:
                check_settings(f"{section}.{name}", setting.cls, nested)
            continue
        problem = setting.problem(value)
        if problem is not None:
            raise SettingError(f"{section}.{name} {value!r}: expected {problem}: set {section}.{name} to such a value")
