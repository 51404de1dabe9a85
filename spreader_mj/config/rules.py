"""Allowed values of a parameter, kept on the dataclass field that holds it.

A field declares its rule with :func:`bounded` (an interval), :func:`components`
(a fixed-length vector whose every component lies in an interval) or
:func:`one_of` (a set of names); the rule lives in the field's metadata under :data:`RULE`.
Every check reads it from there: :func:`check_fields` for a whole dataclass
(``params.validate``, ``reference.BladeProblem``), :func:`field_bounds` for
the command line's value lists, and :func:`allowed` for the text that every
message quotes. Cross-field rules (a blade root inside the disc, a time
constant of at least two steps) stay with their checks, but state their
interval as a :class:`Bounds` too, so that all messages read alike.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from dataclasses import dataclass, field
from typing import Any

RULE = "spreader_mj.rule"
"""Key of a field's rule (a :class:`Bounds` or a tuple of names) in its dataclass metadata."""


class ParameterError(ValueError):
    """A parameter value outside its allowed range (the CLI exits with 2)."""


def _number(v: float) -> str:
    """Shortest text that reads back as ``v``: 180 for 180.0, 1e-06, 4294967295."""
    if isinstance(v, numbers.Integral):
        return str(int(v))
    short = f"{v:g}"
    return short if float(short) == v else repr(float(v))


@dataclass(frozen=True)
class Bounds:
    """An interval of allowed values, each end closed or open.

    ``lo_name``/``hi_name`` only label an end in the text, for a bound that
    is another parameter: ``(0, depth_m = 0.25]``.
    """

    lo: float = -math.inf
    hi: float = math.inf
    lo_inclusive: bool = True
    hi_inclusive: bool = True
    lo_name: str = ""
    hi_name: str = ""

    def contains(self, value: Any) -> bool:
        """True for a finite real number inside the interval."""
        if not isinstance(value, numbers.Real) or not math.isfinite(value):
            return False
        above = value >= self.lo if self.lo_inclusive else value > self.lo
        below = value <= self.hi if self.hi_inclusive else value < self.hi
        return bool(above and below)

    def text(self) -> str:
        """``[lo, hi)``-style text: square brackets for closed ends, round for open ones."""
        lo = f"{self.lo_name} = {_number(self.lo)}" if self.lo_name else _number(self.lo)
        hi = f"{self.hi_name} = {_number(self.hi)}" if self.hi_name else _number(self.hi)
        return f"{'[' if self.lo_inclusive else '('}{lo}, {hi}{']' if self.hi_inclusive else ')'}"

    def replace(self, **changes: Any) -> "Bounds":
        """A copy with some ends changed (a cross-field rule narrowing a field's own range)."""
        return dataclasses.replace(self, **changes)


POSITIVE = Bounds(0.0, math.inf, False, False)
NONNEGATIVE = Bounds(0.0, math.inf, True, False)
UNIT = Bounds(0.0, 1.0)


@dataclass(frozen=True)
class Components:
    """A vector of exactly ``length`` components, each inside ``each`` (a velocity in world axes)."""

    length: int
    each: Bounds

    def contains(self, value: Any) -> bool:
        """True for a tuple or list of ``length`` numbers, each inside ``each``."""
        return (isinstance(value, (tuple, list)) and len(value) == self.length
                and all(self.each.contains(v) for v in value))

    def text(self) -> str:
        """``3 components, each in [-20, 20]``."""
        return f"{self.length} components, each in {self.each.text()}"


def components(default: tuple[float, ...], lo: float | Bounds, hi: float = math.inf) -> Any:
    """A dataclass field with the vector ``default`` whose length is fixed and components bounded."""
    each = lo if isinstance(lo, Bounds) else Bounds(lo, hi)
    return field(default=tuple(default), metadata={RULE: Components(len(default), each)})


def bounded(default: Any, lo: float | Bounds, hi: float = math.inf, *, lo_inclusive: bool = True,
            hi_inclusive: bool = True) -> Any:
    """A dataclass field with ``default`` whose values must lie in an interval.

    ``lo`` may be a whole :class:`Bounds` (:data:`POSITIVE`, :data:`NONNEGATIVE`,
    :data:`UNIT`, or another field's, from :func:`rule_of`).
    """
    rule = lo if isinstance(lo, Bounds) else Bounds(lo, hi, lo_inclusive, hi_inclusive)
    return field(default=default, metadata={RULE: rule})


def one_of(default: str, choices: tuple[str, ...]) -> Any:
    """A dataclass field with ``default`` whose values must be one of ``choices``."""
    return field(default=default, metadata={RULE: tuple(choices)})


def _field(owner: Any, name: str) -> dataclasses.Field:
    for f in dataclasses.fields(owner):
        if f.name == name:
            return f
    raise KeyError(f"{getattr(owner, '__name__', type(owner).__name__)} has no field {name!r}")


def rule_of(owner: Any, name: str) -> Bounds | Components | tuple[str, ...] | None:
    """The rule of field ``name`` of dataclass ``owner`` (class or instance); None if it has none."""
    return _field(owner, name).metadata.get(RULE)


def field_bounds(owner: Any, name: str) -> Bounds:
    """The interval of a numeric field (``--tau`` is checked against ``Geometry.tau_deg``'s)."""
    rule = rule_of(owner, name)
    if not isinstance(rule, Bounds):
        raise KeyError(f"field {name!r} has no numeric range")
    return rule


def allowed(owner: Any, name: str) -> str:
    """Text of the values field ``name`` of ``owner`` allows: ``(0, 180)`` or ``one of a, b``."""
    rule = rule_of(owner, name)
    if isinstance(rule, (Bounds, Components)):
        return rule.text()
    if rule is None:
        raise KeyError(f"field {name!r} has no rule")
    return "one of " + ", ".join(rule)


def shown(value: Any) -> str:
    """``value`` as the errors quote it: numbers short, sequences of numbers in parentheses."""
    if isinstance(value, numbers.Real) and not isinstance(value, bool):
        return _number(value)
    if isinstance(value, (tuple, list)) and all(isinstance(v, numbers.Real) for v in value):
        return "(" + ", ".join(_number(v) for v in value) + ")"
    return repr(value)


def out_of_range(label: str, value: Any, allowed_text: str) -> ParameterError:
    """The error of every range check: names the parameter, its value and what is allowed."""
    return ParameterError(f"{label} = {shown(value)} is out of range; allowed: {allowed_text}")


def check_fields(obj: Any, *, prefix: str = "") -> None:
    """Check every field of dataclass ``obj`` that has a rule; raise for the first that breaks it.

    A field whose value is None is optional and passes. The message names the
    field as ``prefix + name`` (``geometry.tau_deg``).
    """
    for f in dataclasses.fields(obj):
        rule = f.metadata.get(RULE)
        value = getattr(obj, f.name)
        if rule is None or value is None:
            continue
        ok = rule.contains(value) if isinstance(rule, (Bounds, Components)) else value in rule
        if not ok:
            raise out_of_range(prefix + f.name, value, allowed(obj, f.name))
