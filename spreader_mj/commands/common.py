"""Argument handling shared by every command: value lists, ranges, config overrides."""

from __future__ import annotations

import argparse
import math
from typing import Any

from ..params import Config, ParameterError, load_config


def parse_values(text: str, *, name: str, lo: float = -math.inf, hi: float = math.inf) -> list[float]:
    """Parse ``"65,80"`` (a list) or ``"65:90:5"`` (start:stop:step, stop inclusive).

    Raises:
      ParameterError: naming ``name`` and the allowed range, for malformed text,
        a non-positive step, or a value outside [lo, hi].
    """
    text = str(text).strip()
    try:
        if ":" in text:
            parts = [float(p) for p in text.split(":")]
            if len(parts) != 3:
                raise ValueError
            start, stop, step = parts
            if step <= 0 or stop < start:
                raise ParameterError(f"{name} = {text!r}: a range needs start <= stop and step > 0")
            count = int(math.floor((stop - start) / step + 1e-9)) + 1
            values = [round(start + i * step, 10) for i in range(count)]
        else:
            values = [float(p) for p in text.split(",") if p.strip()]
            if not values:
                raise ValueError
    except ValueError:
        raise ParameterError(f"{name} = {text!r} is not a list (a,b,c) or a range (start:stop:step)") from None
    for v in values:
        if not (lo <= v <= hi) or not math.isfinite(v):
            raise ParameterError(f"{name} = {v:g} is out of range; allowed: [{lo:g}, {hi:g}]")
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
