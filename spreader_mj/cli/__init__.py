"""``spreader-mj``: the command line. Each sub-command is a module of this package with a ``register(sub)``."""

from __future__ import annotations

import argparse
import importlib
import re
import sys

from spreader_mj import __version__
from spreader_mj.config.params import ParameterError

COMMANDS = ("model", "run", "reference", "accuracy", "angle", "replay", "sweep", "feed", "params")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="spreader-mj",
        description="Simulate side-throwing centrifugal fertilizer spreaders with MuJoCo.")
    parser.add_argument("--version", action="version", version=f"spreader-mj {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMANDS:
        importlib.import_module(f"spreader_mj.cli.{name}").register(sub)
    return parser


_NEGATIVE = re.compile(r"^-(\d|\.\d)")


def _join_negative_values(parser: argparse.ArgumentParser, argv: list[str]) -> list[str]:
    """``--roi -5,0,600,400`` as ``--roi=-5,0,600,400``.

    argparse reads a token that starts with ``-`` as an option unless it is one
    plain negative number, so a negative list or range after an option that
    takes a value would need the ``=`` form; both forms are accepted.
    """
    sub = next((a for a in parser._actions if isinstance(a, argparse._SubParsersAction)), None)
    command = sub.choices.get(argv[0]) if sub is not None and argv else None
    if command is None:
        return argv
    takes_value = {o for a in command._actions if a.nargs != 0 for o in a.option_strings}
    out: list[str] = []
    for token in argv:
        if out and out[-1] in takes_value and _NEGATIVE.match(token):
            out[-1] = f"{out[-1]}={token}"
        else:
            out.append(token)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(_join_negative_values(parser, list(sys.argv[1:] if argv is None else argv)))
    try:
        return int(args.func(args) or 0)
    except ParameterError as exc:
        print(f"spreader-mj {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"spreader-mj {args.command}: interrupted", file=sys.stderr)
        return 130

