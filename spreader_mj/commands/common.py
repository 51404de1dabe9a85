"""Argument handling shared by every command: value lists, ranges, config overrides."""

from __future__ import annotations

import argparse
import math
from typing import Any

from ..params import Config, ParameterError, load_config


_MAX_VALUES = 10_000


def describe_range(lo: float, hi: float, lo_inclusive: bool = True, hi_inclusive: bool = True) -> str:
    """``[lo, hi)``-style text of an allowed range."""
    return f"{'[' if lo_inclusive else '('}{lo:g}, {hi:g}{']' if hi_inclusive else ')'}"


def parse_values(text: str, *, name: str, lo: float = -math.inf, hi: float = math.inf,
                 lo_inclusive: bool = True, hi_inclusive: bool = True) -> list[float]:
    """Parse ``"80"``, a list ``"65,80"`` or a range ``"65:90:5"`` (start:stop:step, stop inclusive).

    Every value must lie in the range from ``lo`` to ``hi`` (closed unless an
    ``*_inclusive`` flag says otherwise).

    Raises:
      ParameterError: naming ``name``, the offending text or value and the
        allowed range, for malformed text, a non-positive step, stop < start,
        more than 10000 values, or a value out of range.
    """
    allowed = describe_range(lo, hi, lo_inclusive, hi_inclusive)
    raw = str(text).strip()
    try:
        if ":" in raw:
            parts = [float(p) for p in raw.split(":")]
            if len(parts) != 3 or not all(math.isfinite(p) for p in parts):
                raise ValueError
            start, stop, step = parts
            if step <= 0 or stop < start:
                raise ParameterError(f"{name} = {raw!r}: a range start:stop:step needs start <= stop "
                                     f"and step > 0; allowed values: {allowed}")
            count = int(math.floor((stop - start) / step + 1e-9)) + 1
            if count > _MAX_VALUES:
                raise ParameterError(f"{name} = {raw!r} gives {count} values; at most {_MAX_VALUES}")
            values = [round(start + i * step, 10) for i in range(count)]
        else:
            values = [float(p) for p in raw.split(",") if p.strip()]
            if not values:
                raise ValueError
    except ValueError:
        raise ParameterError(f"{name} = {raw!r} is not a number, a list (a,b,c) or a range "
                             f"(start:stop:step); allowed values: {allowed}") from None
    for v in values:
        ok = math.isfinite(v) and (v >= lo if lo_inclusive else v > lo) and (v <= hi if hi_inclusive else v < hi)
        if not ok:
            raise ParameterError(f"{name} = {v:g} is out of range; allowed: {allowed}")
    return values


def add_config_arguments(parser: argparse.ArgumentParser) -> None:
    """``--config FILE`` and repeated ``--set section.field=value`` overrides."""
    parser.add_argument("--config", metavar="FILE", help="TOML file of parameters (see `spreader-mj params`)")
    parser.add_argument("--set", metavar="SECTION.FIELD=VALUE", action="append", default=[],
                        help="override any parameter, e.g. --set feed.feed_phi_deg=100 (repeatable)")


def overrides_from_sets(items: list[str]) -> dict[str, dict[str, Any]]:
    out: dict[str, dict[str, Any]] = {}
    for item in items:
        key, sep, value = item.partition("=")
        section, dot, field = key.strip().partition(".")
        if not sep or not dot or not field:
            raise ParameterError(f"--set {item!r}: expected SECTION.FIELD=VALUE")
        out.setdefault(section, {})[field] = value.strip()
    return out


def config_from_args(args: argparse.Namespace, **sections: dict[str, Any]) -> Config:
    """Defaults ← --config file ← --set overrides ← the command's own flags; validated."""
    overrides = overrides_from_sets(getattr(args, "set", []) or [])
    for section, values in sections.items():
        overrides.setdefault(section, {}).update({k: v for k, v in values.items() if v is not None})
    return load_config(getattr(args, "config", None), overrides=overrides)
