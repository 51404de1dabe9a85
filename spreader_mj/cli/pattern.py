"""``spreader-mj pattern``: the spread pattern on the field of a run, written into its directory.

Reads the run's events.npz, config.toml and the steady window of its
summary.json; writes pattern.json, transverse.csv and pattern.png
(:mod:`spreader_mj.study.pattern_files`). Bad input (a run without landings or
from an older version, working widths outside the pattern, zero travel speed)
is an error, exit status 2, and nothing is written.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from spreader_mj.cli.common import overrides_from_sets
from spreader_mj.config.params import Pattern
from spreader_mj.config.rules import field_bounds
from spreader_mj.config.values import parse_values
from spreader_mj.measure.pattern import DRIVINGS, driving_key, limit_key, spread_pattern
from spreader_mj.study.pattern_files import PATTERN_JSON, PATTERN_PNG, TRANSVERSE_CSV, read_run, write_pattern_files


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "pattern", help="spread pattern on the field: deposit, transverse distribution, CV against working width",
        description="The machine travels toward -x at operation.travel_speed_mps; the parcels fed in the run's "
                    "steady window (summary.json steady_window_s) land on the field. Writes RUN_DIR/pattern.json "
                    "(working width at each CV limit, CV there, application rate; CV(W)), transverse.csv (strips "
                    "and trays) and pattern.png. Racetrack: all bouts one way, tramlines W apart; to-and-fro: "
                    "each tramline driven out and back (the return bout's pattern mirrored in the track), "
                    "tramlines 2W apart, as a machine that throws to one side must drive.")
    p.add_argument("run_dir", metavar="RUN_DIR", help="a run directory made by `spreader-mj run`")
    p.add_argument("--widths", default=None, metavar="START:STOP:STEP",
                   help="working widths W in metres, a range (stop inclusive) or a list (default "
                        "pattern.width_min_m:width_max_m:width_step_m = 4:30:0.5)")
    p.add_argument("--driving", choices=(*DRIVINGS, "both"), default="both", help="bout arrangement (default both)")
    p.add_argument("--tray-m", type=float, default=None,
                   help="width of the trays of a continuous row (sets pattern.tray_width_m and tray_spacing_m; "
                        "default 0.5)")
    p.add_argument("--set", metavar="SECTION.FIELD=VALUE", action="append", default=[],
                   help="override a parameter of the run's config.toml, e.g. --set operation.travel_speed_mps=2.5")
    p.add_argument("--json", action="store_true", help="print pattern.json")
    p.set_defaults(func=run_pattern)


def run_pattern(args: argparse.Namespace) -> int:
    overrides = overrides_from_sets(args.set)
    if args.tray_m is not None:
        overrides.setdefault("pattern", {}).update(tray_width_m=args.tray_m, tray_spacing_m=args.tray_m)
    widths = parse_values(args.widths, name="--widths", bounds=field_bounds(Pattern, "width_min_m")) if args.widths else None
    if widths is not None:  # the range checks of the config apply to these widths too
        overrides.setdefault("pattern", {}).update(width_min_m=min(widths), width_max_m=max(widths))
    events, config, window = read_run(args.run_dir, overrides=overrides)
    drivings = DRIVINGS if args.driving == "both" else (args.driving,)
    sp = spread_pattern(events, window_s=window, config=config, widths_m=widths, drivings=drivings)
    run = Path(args.run_dir)
    c = config
    title = (f"{run.name}: scene {c.run.scene}, τ = {c.geometry.tau_deg:g}°, {c.operation.speed_rpm:g} rpm, "
             f"feed {c.feed.feed_rate_kgps:g} kg/s, travel {c.operation.travel_speed_mps:g} m/s")
    record = write_pattern_files(run, sp, title=title)
    if args.json:
        print(json.dumps(record, indent=2))
        return 0
    print(f"pattern written to {run}/ ({PATTERN_JSON}, {TRANSVERSE_CSV}, {PATTERN_PNG}): {sp.parcels} parcels fed "
          f"{window[0]:g}-{window[1]:g} s, {sp.mass_rate_kgps:.3f} kg/s landed of {sp.set_feed_rate_kgps:g} set, "
          f"at {sp.travel_speed_mps:g} m/s")
    for d in drivings:
        at = sp.at_limits(d)
        parts = []
        for limit in sp.limits_pct:
            a = at[limit_key(limit)]
            if a["working_width_m"] is None:
                parts.append(f"CV ≤ {limit:g} %: none in {sp.widths_m[0]:g}-{sp.widths_m[-1]:g} m")
            else:
                parts.append(f"CV ≤ {limit:g} %: W = {a['working_width_m']:g} m"
                             f"{' (end of the range)' if a['limited_by_range'] else ''}, CV {a['cv_pct']:.1f} % "
                             f"(sampling {a['cv_sampling_pct']:.1f} %), {a['application_rate_kgpha']:.0f} kg/ha")
        print(f"  {driving_key(d)}: " + "; ".join(parts))
    return 0
