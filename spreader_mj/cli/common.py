"""Argument handling shared by every command: value lists, ranges, config overrides."""

from __future__ import annotations

import argparse
from typing import Any

from spreader_mj.config.params import Config, ParameterError, load_config
from spreader_mj.config.rules import field_bounds
from spreader_mj.config.values import parse_values


def add_config_arguments(parser: argparse.ArgumentParser) -> None:
    """``--config FILE`` and repeated ``--set section.field=value`` overrides."""
    parser.add_argument("--config", metavar="FILE", help="TOML file of parameters (see `spreader-mj params`)")
    parser.add_argument("--set", metavar="SECTION.FIELD=VALUE", action="append", default=[],
                        help="override any parameter, e.g. --set feed.feed_phi_deg=100 (repeatable)")


def parse_field_values(text: str, *, flag: str, key: str) -> list[float]:
    """Values of ``flag``, which sets parameter ``key`` (``"geometry.tau_deg"``), checked against that
    field's range; the message names both."""
    section, _, name = key.partition(".")
    return parse_values(text, name=f"{flag} ({key})", bounds=field_bounds(getattr(Config(), section), name))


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
