"""Argument handling shared by every command: value lists, ranges, config overrides."""

from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path
from typing import Any

from spreader_mj.config.params import Config, ParameterError, load_config
from spreader_mj.config.rules import field_bounds
from spreader_mj.config.values import parse_values


def add_config_arguments(parser: argparse.ArgumentParser) -> None:
    """``--config FILE`` and repeated ``--set section.field=value`` overrides."""
    parser.add_argument("--config", metavar="FILE", help="TOML file of parameters (see `spreader-mj params`), or a shipped one: "
                             "configs/study_dem.toml (the study's DEM contact table)")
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


def check_output_location(path: str | Path, *, name: str = "--out") -> None:
    """Refuse, before anything is simulated, an output directory that cannot be made.

    ``path`` may be a directory (it is replaced later only where the command
    allows it) or not exist yet; a file there, a file or nothing writable among
    its parents is a ``ParameterError``. The check creates one empty directory
    in the nearest existing parent and removes it, so it leaves nothing behind.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ParameterError(f"{name} {path} is a file, not a directory; choose another {name}")
    parent = path.parent.absolute()
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise ParameterError(f"{name} {path}: {parent} is a file, so no directory can be made under it")
    try:
        os.rmdir(tempfile.mkdtemp(prefix=".spreader-mj-probe.", dir=parent))
    except OSError as exc:
        raise ParameterError(f"{name} {path}: cannot create a directory in {parent} "
                             f"({exc.strerror or type(exc).__name__})") from None


def check_feeds_in_time(config: Config) -> None:
    """Refuse a ``full`` run that ends before its hopper's baffle opens: it would feed nothing.

    The full scene's discs get their first parcel only after the baffle opens
    at ``hopper.baffle_open_time_s`` (and the parcels have fallen from the
    outlet), so such a run would succeed with no figure to show.
    """
    if config.run.scene == "full" and config.run.duration_s <= config.hopper.baffle_open_time_s:
        raise ParameterError(
            f"run.duration_s = {config.run.duration_s:g} s ends before the hopper's baffle opens at "
            f"hopper.baffle_open_time_s = {config.hopper.baffle_open_time_s:g} s, so scene 'full' would feed "
            f"nothing to the discs; allowed: run.duration_s > {config.hopper.baffle_open_time_s:g} s "
            f"(the steady feed starts 0.2 s after the baffle is fully open)")
