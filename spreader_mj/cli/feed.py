"""``spreader-mj feed``: turn a full-machine run's measured feed into the inlet settings of the cheap scenes."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from spreader_mj.machine.frames import SIDES
from spreader_mj.sim.hopper import ARRIVALS_FILE, feed_settings, feed_settings_toml, resampled_feed_settings
from spreader_mj.config.landings import LandingSet, read_landings, write_landings
from spreader_mj.config.files import write_atomic
from spreader_mj.config.params import ParameterError, load_config


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "feed", help="inlet settings ([feed]) that make single/dual feed like a full-machine run",
        description="Read RUN_DIR/feed_measured.json and feed_landings.npz of a `spreader-mj run --scene full` "
                    "and write the [feed] section that makes the single/dual scenes' inlets deliver the same "
                    "feed. --inlet landings (default): the inlets draw from the measured arrival states "
                    "(feed.landings_file; with --out they are written beside it as STEM_landings.npz) at the "
                    "measured rate (feed_rate_kgps, parcels_per_second). --inlet patch: the square patch's "
                    "summary of them (feed_phi_deg, feed_radius_m, feed_spread_m, inlet_gap_m, inlet_height_m = 0, "
                    "inlet_velocity_mps, "
                    "feed_rate_kgps, parcels_per_second). Use it with `spreader-mj run --scene dual --config FEED.toml`.")
    p.add_argument("run_dir", metavar="RUN_DIR", help="run directory of a full-scene run")
    p.add_argument("--out", help="TOML file to write (default: print it)")
    p.add_argument("--inlet", choices=["landings", "patch"], default="landings",
                   help="draw from the measured arrival states (default) or summarise them as the square patch")
    p.add_argument("--timing", choices=["steady", "measured"], default="steady",
                   help="feed.landings_timing of --inlet landings: resample the steady window's states at its "
                        "rate (default) or replay every state at its measured time")
    p.add_argument("--disc", choices=["both", "px", "nx"], default="both",
                   help="each disc fed from its own measured states (default; the patch pools both) or both "
                        "from one disc's (mirrored onto the other)")
    p.add_argument("--json", action="store_true", help="print the settings and the landing statistics as JSON")
    p.add_argument("--force", action="store_true", help="replace an existing --out file")
    p.set_defaults(func=run_feed)


def run_feed(args: argparse.Namespace) -> int:
    run_dir = Path(args.run_dir)
    path = run_dir / "feed_measured.json"
    if not path.is_file():
        raise ParameterError(f"{path} does not exist: RUN_DIR must be a complete run of scene 'full'")
    measured = json.loads(path.read_text())
    if not measured.get("arrivals", {}).get("states", 1):
        hopper = measured.get("hopper", {})
        ran = (f"it ended at t = {load_config(run_dir / 'config.toml').run.duration_s:g} s"
               if (run_dir / "config.toml").is_file() else "it ended")
        raise ParameterError(
            f"{run_dir}: no parcel reached the discs in this run, so it measured no feed: {ran}, and the "
            f"hopper's baffle opens at hopper.baffle_open_time_s = {hopper.get('baffle_open_time_s', '?')} s, "
            f"after which the parcels still fall to the discs; rerun the full scene with a longer run.duration_s")
    out = Path(args.out) if args.out else None
    if out is not None and out.exists() and not args.force:
        raise ParameterError(f"--out {out} exists; pass --force to replace it")
    try:
        if args.inlet == "patch":
            config = load_config(run_dir / "config.toml") if (run_dir / "config.toml").is_file() else None
            settings = feed_settings(measured, config, disc=args.disc)
        else:
            source, name = _landings(run_dir, out, disc=args.disc)
            settings = resampled_feed_settings(measured, name, disc=args.disc, timing=args.timing)
    except ValueError as exc:
        raise ParameterError(f"{path}: {exc}") from None
    text = feed_settings_toml(settings, source=f"{run_dir}, disc {args.disc}, inlet {args.inlet}")
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        if args.inlet == "landings":
            write_landings(out.parent / settings["landings_file"],
                           source if args.disc == "both" else source.subset(source.disc == SIDES[args.disc]))
        write_atomic(out, text)
    if args.json:
        print(json.dumps({"feed": settings, "landing": measured["landing"][args.disc],
                          "arrivals": measured.get("arrivals"), "steady": measured["steady"]}, indent=2))
    elif out is None:
        print(text, end="")
    else:
        print(f"[feed] written to {args.out}: " + ", ".join(f"{k} = {v}" for k, v in settings.items()))
    return 0


def _landings(run_dir: Path, out: Path | None, *, disc: str) -> tuple[LandingSet, str]:
    """The run's arrival states and the settings' ``feed.landings_file``: a file beside --out
    (named relative to it, written by the caller), else the run's own set."""
    path = run_dir / ARRIVALS_FILE
    try:
        source = read_landings(path)
    except ValueError as exc:
        raise ValueError(f"its arrival states are not usable ({exc}); rerun the full scene with this version") from None
    if out is not None:
        return source, f"{out.stem}_landings.npz"
    if disc != "both":
        raise ValueError(f"--disc {disc} with --inlet landings needs --out: it writes that disc's states")
    return source, str(path.resolve())
