"""``spreader-mj``: the command line. Each sub-command is a module of this package with a ``register(sub)``."""

from __future__ import annotations

import argparse
import importlib
import os
import re
import sys

from spreader_mj import __version__
from spreader_mj.config.params import ParameterError

COMMANDS = ("model", "run", "reference", "accuracy", "angle", "replay", "sweep", "sensitivity", "fit", "feed",
            "pattern", "params")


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


def _stdout_reader_gone() -> bool:
    """True when stdout is a pipe whose reading end is closed (``spreader-mj params | head -1``)."""
    import select

    try:
        poll = select.poll()
        poll.register(sys.stdout.fileno(), select.POLLOUT)
        return any(events & select.POLLERR for _, events in poll.poll(0))
    except (AttributeError, OSError, ValueError):  # no poll (Windows), or stdout is no file
        return False


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(_join_negative_values(parser, list(sys.argv[1:] if argv is None else argv)))
    try:
        code = int(args.func(args) or 0)
        sys.stdout.flush()  # a reader that is gone (`| head`) shows here, not as an error at exit
        return code
    except BrokenPipeError:
        if not _stdout_reader_gone():
            raise  # some other pipe
        # stop quietly, with the shell's code for SIGPIPE; nothing is left to flush at exit
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
    except ParameterError as exc:
        print(f"spreader-mj {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"spreader-mj {args.command}: interrupted", file=sys.stderr)
        return 130

