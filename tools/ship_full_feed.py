"""Measure the feed the cheap scenes ship with (``configs/full_feed.toml``) on the ``full`` scene.

    PYTHONPATH=. python tools/ship_full_feed.py --run runs/full_feed     # run the full scene, then ship
    PYTHONPATH=. python tools/ship_full_feed.py --from runs/full_feed    # ship an existing full run

Runs ``spreader-mj run --scene full`` with the study's phase times (fill 0–2 s,
throw 2–6.5 s) and the coarse hopper that measures nearly the same machine at a
third of the cost (``hopper.parcel_diameter_m = 0.025``, ``hopper.timestep_s =
1e-3``; docs/full_machine.md), then writes into ``spreader_mj/configs/``:

* ``full_feed.toml``: the ``[feed]`` that ``spreader-mj feed RUN --out
  full_feed.toml`` writes (inlets drawing from the landing set at the steady
  window's measured rate);
* ``full_feed_landings.npz``: the full run's arrival states (the landing set);
* ``full_feed_measured.json``: what the full run threw — exit speed,
  exit elevation and both discs' fan edges, each with its standard error —
  and where it came from (the command, the code's commit, the full run's
  parameters). ``tests/test_shipped_feed.py`` holds a dual run fed from the
  shipped set to these figures.

The arrival states do not depend on the disc speed within their spread
(measured at 500/700/900 rpm: docs/full_machine.md), so one set, measured at
the default 700 rpm, serves every speed.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

from spreader_mj.cli import main as cli_main
from spreader_mj.config.files import write_atomic, write_json
from spreader_mj.config.shipped import FULL_FEED, SHIPPED_DIR

ROOT = Path(__file__).resolve().parents[1]
RUN_ARGS = ["--scene", "full", "--duration", "6.5", "--set", "hopper.parcel_diameter_m=0.025",
            "--set", "hopper.timestep_s=1e-3"]
"""The full run the shipped feed is measured on: the study's phase times, the coarse hopper."""
MEASURED = "full_feed_measured.json"
FIGURES = ("exit_speed_mps", "exit_elevation_deg", "fan_particles", "steady_window_s", "mass_balance_kg", "removals")
"""The full run's summary figures the shipped feed must reproduce, and the bookkeeping beside them."""


def _commit() -> str:
    done = subprocess.run(["git", "-C", str(ROOT), "describe", "--always", "--dirty"], capture_output=True, text=True)
    return done.stdout.strip() or "unknown"


def ship(run_dir: Path) -> Path:
    """Write full_feed.toml, its landing set and full_feed_measured.json from the full run in ``run_dir``."""
    out = SHIPPED_DIR / FULL_FEED
    code = cli_main(["feed", str(run_dir), "--out", str(out), "--force"])
    if code:
        raise SystemExit(code)
    # The header names the run directory it came from: a scratch path nobody else has.
    text, scratch = out.read_text(), f"({run_dir},"
    if scratch not in text:
        raise SystemExit(f"{out}: its header does not name {run_dir} as `spreader-mj feed` writes it; "
                         f"update ship() to the header's new form")
    write_atomic(out, text.replace(scratch, "(tools/ship_full_feed.py, full_feed_measured.json,", 1))
    summary = json.loads((run_dir / "summary.json").read_text())
    measured = json.loads((run_dir / "feed_measured.json").read_text())
    write_json(SHIPPED_DIR / MEASURED, {
        "command": "spreader-mj run " + " ".join(RUN_ARGS),
        "commit": _commit(),
        "config_toml": (run_dir / "config.toml").read_text(),
        "full_run": {k: summary[k] for k in FIGURES},
        "landing": measured["landing"],
        "arrivals": measured["arrivals"],
        "steady": measured["steady"],
    })
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--run", metavar="RUN_DIR", help="run the full scene into RUN_DIR (new), then ship it")
    g.add_argument("--from", dest="source", metavar="RUN_DIR", help="ship this complete full run")
    args = p.parse_args(argv)
    run_dir = Path(args.run or args.source)
    if args.run:
        code = cli_main(["run", *RUN_ARGS, "--out", str(run_dir)])
        if code:
            return code
    print(f"shipped {ship(run_dir)} (and {FULL_FEED.replace('.toml', '_landings.npz')}, {MEASURED})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
