"""``spreader-mj run``: one simulation, written as a run directory."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from spreader_mj.study.jobs import RunFailed, run_job
from spreader_mj.config.params import SCENES, ParameterError
from spreader_mj.study.rundir import FAILED_SUFFIX, is_complete
from spreader_mj.cli.common import (add_config_arguments, check_feeds_in_time, check_output_location, config_from_args,
                                    parse_field_values)


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "run", help="simulate one run and write its run directory",
        description="Simulate the spreader and write runs/NAME/ (summary.json, events.npz, config.toml, "
                    "model.xml, and with --render/--rerun the images and recording.rrd). The directory "
                    "appears only when the run is complete.")
    p.add_argument("--scene", choices=SCENES[1:], default=None, help="single (default), dual or full")
    p.add_argument("--tau", default=None,
                   help="blade–disc angle τ in degrees (default 80); a list 65,80 or range 65:90:5 runs each "
                        "into OUT/tau<τ>_rpm<rpm>/")
    p.add_argument("--rpm", default=None, help="disc speed (default 700); a list or range as for --tau")
    p.add_argument("--duration", type=float, default=None, help="simulated seconds (default 2.0)")
    p.add_argument("--seed", type=int, default=None, help="random seed of the feed (default 1)")
    p.add_argument("--out", required=True, help="run directory to create, e.g. runs/NAME")
    p.add_argument("--no-drag", action="store_true", help="flight in vacuum, as the study's EDEM model")
    p.add_argument("--render", action="store_true", help="render the long exposure (composite.png, measured), photo.png and snapshot.png")
    p.add_argument("--rerun", action="store_true", help="write a Rerun recording (recording.rrd)")
    p.add_argument("--force", action="store_true", help="replace an existing run directory")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    add_config_arguments(p)
    p.set_defaults(func=run_run)


class Progress:
    """The simulated time as a ``tqdm`` bar on stderr (none when stderr is not a terminal)."""

    def __init__(self, total_s: float, *, stream=None):
        from tqdm import tqdm

        stream = stream if stream is not None else sys.stderr
        self.bar = tqdm(total=total_s, file=stream, disable=not stream.isatty(), mininterval=0.2,
                        bar_format="{l_bar}{bar}| t = {n:.2f}/{total:.2f} s [{elapsed}<{remaining}]")

    def __call__(self, t: float) -> None:
        self.bar.update(min(t, self.bar.total) - self.bar.n)
        if self.bar.n >= self.bar.total:
            self.bar.close()

    def close(self) -> None:
        self.bar.close()


def run_run(args: argparse.Namespace) -> int:
    taus = [None] if args.tau is None else parse_field_values(args.tau, flag="--tau", key="geometry.tau_deg")
    rpms = [None] if args.rpm is None else parse_field_values(args.rpm, flag="--rpm", key="operation.speed_rpm")
    configs = [config_from_args(
        args, run={"scene": args.scene, "duration_s": args.duration, "seed": args.seed},
        geometry={"tau_deg": tau}, operation={"speed_rpm": rpm},
        flight={"drag": False} if args.no_drag else {}) for tau in taus for rpm in rpms]
    if configs[0].run.scene == "particle":
        raise ParameterError("run.scene = 'particle' is for `spreader-mj reference`/accuracy; "
                             f"allowed here: {', '.join(SCENES[1:])}")
    for config in configs:
        check_feeds_in_time(config)
    base = Path(args.out)
    outs = ([base] if len(configs) == 1 else
            [base / f"tau{c.geometry.tau_deg:g}_rpm{c.operation.speed_rpm:g}" for c in configs])
    for out in outs:
        check_output_location(out)
        if out.exists() and not args.force:
            state = "a complete run" if is_complete(out) else "something"
            raise ParameterError(f"--out {out} already holds {state}; pass --force to replace it")
    code = 0
    for config, out in zip(configs, outs):
        if len(configs) > 1:
            print(f"τ = {config.geometry.tau_deg:g}°, {config.operation.speed_rpm:g} rpm → {out}", file=sys.stderr)
        failed = out.with_name(out.name + FAILED_SUFFIX)
        if failed.exists():
            held = " (its recording included)" if (failed / "recording.rrd").exists() else ""
            print(f"note: {failed}/ of an earlier attempt{held} is replaced by this run", file=sys.stderr)
        progress = Progress(config.run.duration_s)
        try:
            summary = run_job(config, out, render=args.render, rerun=args.rerun, progress=progress)
        except RunFailed as exc:
            if exc.info.get("reason") == "interrupted":
                print(f"spreader-mj run: interrupted: {exc}", file=sys.stderr)
                return 130
            print(f"spreader-mj run: stopped: {exc}", file=sys.stderr)
            code = 3
            continue
        finally:
            progress.close()
        if args.json:
            print(json.dumps(summary, indent=2))
        else:
            _print_summary(summary, out)
    return code


def _fmt(value, unit="") -> str:
    return "n/a" if value is None else f"{value:.2f}{unit}"


def _se(value, se, unit="") -> str:
    return _fmt(value, unit) if value is None or se is None else f"{value:.2f} ± {se:.2f}{unit}"


def _print_summary(s: dict, out: Path) -> None:
    t, v, f, m = s["throw_distance_m"], s["exit_speed_mps"], s["fan_particles"], s["mass_balance_kg"]
    w = s["steady_window_s"]
    window = (f"stream metrics over parcels fed in {w['start']:.2f}–{w['end']:.2f} s" if w["end"] > w["start"] else
              "no steady window (the run is too short: see below)")
    print(f"run written to {out}/ ({s['particles_simulated']} parcels, {s['wall_time_s']:.1f} s wall "
          f"for {s['sim_time_s']:.2f} s simulated); {window}")
    if not s["particles_simulated"]:
        why = (" (scene full: the hopper's baffle opens at hopper.baffle_open_time_s and the parcels then "
               "fall to the discs)" if s.get("scene") == "full" else "")
        print(f"  warning: no parcel was fed in {s['sim_time_s']:g} s{why}, so every figure is n/a; "
              f"run longer", file=sys.stderr)
    print(f"  throw distance p50/p90/p95: {_se(t['p50'], t.get('p50_se'))} / {_se(t['p90'], t.get('p90_se'))} / "
          f"{_se(t['p95'], t.get('p95_se'), ' m')}  (mass-weighted landing y, {t.get('parcels', 0)} thrown parcels)")
    print(f"  exit speed mean (p5–p95): {_se(v['mean'], v.get('mean_se'))} ({_fmt(v['p5'])}–{_fmt(v['p95'], ' m/s')})")
    print(f"  fan (particles, long exposure): inner {_se(f['inner_edge_deg'], f.get('inner_edge_se_deg'), '°')}, "
          f"outer {_se(f['outer_edge_deg'], f.get('outer_edge_se_deg'), '°')}, "
          f"scattering {_se(f['scattering_angle_deg'], f.get('scattering_angle_se_deg'), '°')}")
    if f.get("nx"):
        n = f["nx"]
        print(f"  fan nx (particles): inner {_se(n['inner_edge_deg'], n.get('inner_edge_se_deg'), '°')}, "
              f"outer {_se(n['outer_edge_deg'], n.get('outer_edge_se_deg'), '°')}")
    two = "two discs (one disc mirrored in x = 0)" if s.get("scene") == "single" else "two discs"
    print(f"  {two}: overall (combined fan) "
          f"{_se(f.get('overall_scattering_angle_deg'), f.get('overall_scattering_angle_se_deg'), '°')}; "
          f"study's outer+outer {_fmt(f.get('outer_px_plus_outer_nx_deg'), '°')}, "
          f"overlap/separation {_fmt(f.get('overlap_separation_deg'), '°')}")
    if w["end"] <= w["start"]:
        print(f"  no fan angles: the steady window {w['start']:g}–{w['end']:g} s is empty "
              f"(measure.steady_start_s after spreading starts to measure.steady_end_margin_s before the "
              f"run's end, {s['sim_time_s']:g} s); run longer", file=sys.stderr)
    elif f.get("note") and f["scattering_angle_deg"] is None:
        print(f"  fan (particles): {f['note']}", file=sys.stderr)
    if "fan_image" in s and s["fan_image"]:
        _print_image_fan(s["fan_image"])
    print(f"  mass (kg): fed {m['fed']:.3f} = landed by the end {m['landed_by_end']:.3f} + in the air at the end "
          f"(flown on) {m['airborne_at_end_flown_on']:.3f} + on unit {m['on_unit']:.3f} + removed {m['removed']:.3f} "
          f"+ lost {m['lost']:.3f}")
    missed = s.get("missed_unit") or {}
    if missed.get("parcels"):
        print(f"  fell past the unit without touching it: {missed['parcels']} parcels, {missed['mass_kg']:.3g} kg, "
              f"{100 * missed['fraction_of_fed_mass']:.3g} % of the mass fed in the steady window (not thrown)")
    r = s["removals"]
    if r["count"]:
        why = ", ".join(f"{reason} {n}" for reason, n in r["by_reason"].items() if n)
        print(f"  removed {r['count']} parcel(s) a guard found at fault ({why}): {r['mass_kg']:.3g} kg, "
              f"{100 * r['fraction_of_fed_mass']:.3g} % of the fed mass (events.npz removal_*)")
    regrown = (s.get("solver_checks") or {}).get("pool_regrown") or []
    if regrown:
        steps = "; ".join(f"size class {g['size_class']} at {g['time_s']:.3f} s: {g['bodies_per_disc']} → "
                          f"{g['regrown_to']}" for g in regrown)
        print(f"  pool regrown and the run restarted ({steps} bodies a disc; the result is that of the larger "
              f"pool, {s['timings_s'].get('pool_regrowth_s', 0):.1f} s spent on the restarts)")
    sp = s.get("spread_pattern") or {}
    if "racetrack" in sp:
        widths = "; ".join(
            f"{driving}: " + ", ".join(f"{_fmt(at['working_width_m'], ' m')} at {key.removeprefix('cv_').removesuffix('pct').replace('_', '.')} %"
                                       for key, at in sp[driving].items() if isinstance(at, dict))
            for driving in ("to_and_fro", "racetrack"))
        print(f"  spread pattern ({sp['parcels']} parcels): working width at CV limit: {widths}")
    if sp.get("note"):
        print(f"  spread pattern: {sp['note']}")


def _print_image_fan(fi: dict) -> None:
    """The image's fan: per disc for two discs, as summary.json's fan_image holds it."""
    for name, part in ((("px", fi.get("px")), ("nx", fi.get("nx"))) if "px" in fi else (("", fi),)):
        if not part:
            continue
        label = f"fan (image{', ' + name if name else ''})"
        if "error" in part:
            print(f"  {label}: n/a")
            print(f"  {label} not measured: {part['error']}", file=sys.stderr)
            continue
        print(f"  {label}: inner {_fmt(part.get('inner_edge_deg'), '°')}, outer {_fmt(part.get('outer_edge_deg'), '°')}, "
              f"scattering {_fmt(part.get('scattering_angle_deg'), '°')}"
              + ("  (image split at x = 0)" if name else ""))
    c = fi.get("combined_fan")
    if c:
        print("  fan (image, both discs): overall (combined fan) "
              + (f"n/a ({c['error']})" if "error" in c else _fmt(c["overall_scattering_angle_deg"], "°")))
