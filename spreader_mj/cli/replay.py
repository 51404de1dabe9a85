"""``spreader-mj replay``: open a run's Rerun recording in the viewer, or say how to."""

from __future__ import annotations

import argparse
import os
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

from spreader_mj.config.params import ParameterError

RECORDING = "recording.rrd"


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "replay", help="open a run's recording.rrd in the Rerun viewer",
        description="Open RUN_DIR/recording.rrd (written by `spreader-mj run --rerun`) in the Rerun viewer. "
                    "Without a display (no DISPLAY or WAYLAND_DISPLAY; with --web too: there is no browser "
                    "to open), or with --print, start nothing and print the command that opens it elsewhere. The viewer must be the rerun-sdk version the file was "
                    "written with.")
    p.add_argument("run_dir", metavar="RUN_DIR", help="run directory (or the .rrd file itself)")
    p.add_argument("--print", dest="print_only", action="store_true",
                   help="only print the command that opens the recording")
    p.add_argument("--web", action="store_true", help="open it in the browser (rerun --web-viewer)")
    p.set_defaults(func=run_replay)


def recording_path(run_dir: str | Path) -> Path:
    """The recording of a run directory (or the file itself); ParameterError when there is none."""
    p = Path(run_dir)
    if p.is_file() and p.suffix == ".rrd":
        return p
    failed = p.with_name(p.name + ".failed")
    for d in (p, failed):
        if (d / RECORDING).is_file():
            return d / RECORDING
    if not p.exists() and not failed.exists():
        raise ParameterError(f"{p} does not exist")
    raise ParameterError(f"no {RECORDING} in {p}; write one with `spreader-mj run --rerun --out {p}`")


def has_display(environ=None) -> bool:
    """A desktop session the native viewer could open a window in."""
    env = os.environ if environ is None else environ
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(env.get("DISPLAY") or env.get("WAYLAND_DISPLAY"))


def _sdk_version() -> str | None:
    try:
        from importlib.metadata import version
        return version("rerun-sdk")
    except Exception:  # pragma: no cover
        return None


def viewer_command(path: Path, *, web: bool = False) -> list[str]:
    """The argv that opens ``path``: the ``rerun`` script, else ``python -m rerun``."""
    exe = shutil.which("rerun")
    base = [exe] if exe else [sys.executable, "-m", "rerun"]
    return [*base, *(["--web-viewer"] if web else []), str(path)]


def print_commands(path: Path, *, reason: str | None = None, stream=None) -> None:
    """The commands on ``stream`` (stdout), what they are for on stderr."""
    stream = sys.stdout if stream is None else stream
    version = _sdk_version()
    shown = shlex.quote(str(path.resolve()))
    if reason:
        print(f"spreader-mj replay: {reason}", file=sys.stderr)
    print(f"open the recording with rerun-sdk {version or '(the version that wrote it)'}:", file=sys.stderr)
    print(f"rerun {shown}", file=stream)
    print(f"rerun --web-viewer {shown}", file=stream)


def run_replay(args: argparse.Namespace) -> int:
    path = recording_path(args.run_dir)
    if args.print_only:
        print_commands(path)
        return 0
    if not has_display():  # a web viewer, too, needs a browser here: start nothing that would linger
        print_commands(path, reason="no display here (DISPLAY / WAYLAND_DISPLAY unset): nothing was opened")
        return 0
    argv = viewer_command(path, web=args.web)
    try:
        proc = subprocess.Popen(argv, start_new_session=True)
    except OSError as exc:
        print_commands(path, reason=f"could not start the viewer ({exc})")
        return 1
    try:
        code = proc.wait(timeout=3.0)
    except subprocess.TimeoutExpired:  # the viewer is up and stays up
        if args.web:
            print(f"serving {path} to the browser in the Rerun web viewer (pid {proc.pid}; it serves until "
                  f"stopped: kill {proc.pid})", file=sys.stderr)
        else:
            print(f"opened {path} in the Rerun viewer (pid {proc.pid})", file=sys.stderr)
        return 0
    if code != 0:
        print_commands(path, reason=f"the viewer exited with status {code}")
        return 1
    return 0  # handed to an already running viewer
