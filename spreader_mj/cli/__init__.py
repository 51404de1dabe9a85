"""``spreader-mj``: the command line. Each sub-command is a module of this package with a ``register(sub)``."""

from __future__ import annotations

import argparse
import importlib
import sys

from spreader_mj.config.params import ParameterError

COMMANDS = ("model", "run", "reference", "accuracy", "angle", "replay", "sweep", "feed", "pattern", "params")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="spreader-mj",
        description="Simulate side-throwing centrifugal fertilizer spreaders with MuJoCo.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMANDS:
        importlib.import_module(f"spreader_mj.cli.{name}").register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except ParameterError as exc:
        print(f"spreader-mj {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"spreader-mj {args.command}: interrupted", file=sys.stderr)
        return 130

