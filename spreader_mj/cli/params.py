"""``spreader-mj params``: print every parameter as TOML, ready to edit and pass to --config."""

from __future__ import annotations

import argparse
import sys

from spreader_mj.config.params import to_toml
from spreader_mj.cli.common import add_config_arguments, config_from_args


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "params", help="print all parameters as TOML",
        description="Print the effective parameters (defaults, updated by --config and --set) as TOML. "
                    "Edit the output and pass it back with --config to any command. Units are in the "
                    "names; docstrings in spreader_mj/config/params.py say what each one means.")
    add_config_arguments(p)
    p.set_defaults(func=run_params)


def run_params(args: argparse.Namespace) -> int:
    sys.stdout.write(to_toml(config_from_args(args)))
    return 0
