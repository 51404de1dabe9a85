"""``spreader-mj feed``: turn a full-machine run's measured feed into the inlet settings of the cheap scenes."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from ..hopper import feed_settings, feed_settings_toml
from ..params import ParameterError, load_config


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "feed", help="inlet settings ([feed]) that make single/dual feed like a full-machine run",
        description="Read RUN_DIR/feed_measured.json of a `spreader-mj run --scene full` and write the [feed] "
                    "section (feed_phi_deg, feed_radius_m, feed_spread_m, inlet_gap_m, inlet_speed_mps, "
                    "feed_rate_kgps, parcels_per_second) that makes the single/dual scenes' inlets deliver "
                    "the same feed. Use it with `spreader-mj run --scene dual --config FEED.toml`.")
    p.add_argument("run_dir", metavar="RUN_DIR", help="run directory of a full-scene run")
    p.add_argument("--out", help="TOML file to write (default: print it)")
    p.add_argument("--disc", choices=["both", "px", "nx"], default="both",
                   help="landings of both discs pooled (default, in each disc's own axes) or of one")
    p.add_argument("--json", action="store_true", help="print the settings and the landing statistics as JSON")
    p.add_argument("--force", action="store_true", help="replace an existing --out file")
    p.set_defaults(func=run_feed)


def run_feed(args: argparse.Namespace) -> int:
    run_dir = Path(args.run_dir)
    path = run_dir / "feed_measured.json"
    if not path.is_file():
        raise ParameterError(f"{path} does not exist: RUN_DIR must be a complete run of scene 'full'")
    measured = json.loads(path.read_text())
    config = load_config(run_dir / "config.toml") if (run_dir / "config.toml").is_file() else None
    try:
        settings = feed_settings(measured, config, disc=args.disc)
    except ValueError as exc:
        raise ParameterError(f"{path}: {exc}") from None
    text = feed_settings_toml(settings, source=f"{run_dir}, disc {args.disc}")
    if args.out:
        out = Path(args.out)
        if out.exists() and not args.force:
            raise ParameterError(f"--out {out} exists; pass --force to replace it")
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text)
    if args.json:
        print(json.dumps({"feed": settings, "landing": measured["landing"][args.disc],
                          "steady": measured["steady"]}, indent=2))
    elif not args.out:
        print(text, end="")
    else:
        print(f"[feed] written to {args.out}: " + ", ".join(f"{k} = {v}" for k, v in settings.items()))
    return 0
