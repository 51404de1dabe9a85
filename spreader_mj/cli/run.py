"""``spreader-mj run``: one simulation, written as a run directory."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from spreader_mj.study.jobs import RunFailed, run_job
from spreader_mj.config.params import SCENES, ParameterError
from spreader_mj.study.rundir import is_complete
from spreader_mj.cli.common import add_config_arguments, config_from_args, parse_field_values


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
    p.add_argument("--render", action="store_true", help="render the snapshot and measure angles from it")
    p.add_argument("--rerun", action="store_true", help="write a Rerun recording (recording.rrd)")
    p.add_argument("--force", action="store_true", help="replace an existing run directory")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    add_config_arguments(p)
    p.set_defaults(func=run_run)


class Progress:
    """A one-line progress bar on stderr (a line per 10 % when stderr is not a terminal)."""

    def __init__(self, total_s: float, *, stream=None):
        self.total, self.stream = total_s, stream if stream is not None else sys.stderr
        self.tty = self.stream.isatty()
        self.start = time.perf_counter()
        self.last_print = 0.0
        self.last_decile = -1

    def __call__(self, t: float) -> None:
        frac = min(t / self.total, 1.0) if self.total > 0 else 1.0
        now = time.perf_counter()
        decile = int(frac * 10)
        if self.tty and now - self.last_print < 0.2 and frac < 1.0:
            return
        if not self.tty and decile == self.last_decile:
            return
        self.last_print, self.last_decile = now, decile
        elapsed = now - self.start
        eta = elapsed / frac - elapsed if frac > 0 else float("nan")
        bar = "#" * int(frac * 30)
        line = f"[{bar:<30}] {100 * frac:5.1f}%  t = {t:.2f}/{self.total:.2f} s  {elapsed:.0f} s, eta {eta:.0f} s"
        self.stream.write(("\r" + line) if self.tty else line + "\n")
        if self.tty and frac >= 1.0:
            self.stream.write("\n")
        self.stream.flush()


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
    base = Path(args.out)
    outs = ([base] if len(configs) == 1 else
            [base / f"tau{c.geometry.tau_deg:g}_rpm{c.operation.speed_rpm:g}" for c in configs])
    for out in outs:
        if out.exists() and not args.force:
            state = "a complete run" if is_complete(out) else "something"
            raise ParameterError(f"--out {out} already holds {state}; pass --force to replace it")
    code = 0
    for config, out in zip(configs, outs):
        if len(configs) > 1:
            print(f"τ = {config.geometry.tau_deg:g}°, {config.operation.speed_rpm:g} rpm → {out}", file=sys.stderr)
        try:
            summary = run_job(config, out, render=args.render, rerun=args.rerun,
                              progress=Progress(config.run.duration_s))
        except RunFailed as exc:
            print(f"spreader-mj run: stopped: {exc}", file=sys.stderr)
            code = 3
            continue
        if args.json:
            print(json.dumps(summary, indent=2))
        else:
            _print_summary(summary, out)
    return code


def _fmt(value, unit="") -> str:
    return "n/a" if value is None else f"{value:.2f}{unit}"


def _print_summary(s: dict, out: Path) -> None:
    t, v, f, m = s["throw_distance_m"], s["exit_speed_mps"], s["fan_particles"], s["mass_balance_kg"]
    print(f"run written to {out}/ ({s['particles_simulated']} parcels, {s['wall_time_s']:.1f} s wall "
          f"for {s['sim_time_s']:.2f} s simulated)")
    print(f"  throw distance p50/p90/p95: {_fmt(t['p50'])} / {_fmt(t['p90'])} / {_fmt(t['p95'], ' m')}"
          f"  (mass-weighted landing y, {t.get('parcels', 0)} landed parcels)")
    print(f"  exit speed mean (p5–p95): {_fmt(v['mean'])} ({_fmt(v['p5'])}–{_fmt(v['p95'], ' m/s')})")
    print(f"  fan (particles): inner {_fmt(f['inner_edge_deg'], '°')}, outer {_fmt(f['outer_edge_deg'], '°')}, "
          f"scattering {_fmt(f['scattering_angle_deg'], '°')}; two discs: overall "
          f"{_fmt(f['overall_scattering_angle_deg'], '°')}, overlap/separation {_fmt(f['overlap_separation_deg'], '°')}")
    if "fan_image" in s and s["fan_image"]:
        fi = s["fan_image"]
        print(f"  fan (image): inner {_fmt(fi.get('inner_edge_deg'), '°')}, outer {_fmt(fi.get('outer_edge_deg'), '°')}, "
              f"scattering {_fmt(fi.get('scattering_angle_deg'), '°')}")
    print(f"  mass (kg): fed {m['fed']:.3f} = landed {m['landed']:.3f} + airborne {m['airborne']:.3f} "
          f"+ on unit {m['on_unit']:.3f} + removed {m['removed']:.3f} + lost {m['lost']:.3f}")
    r = s["removals"]
    if r["count"]:
        why = ", ".join(f"{reason} {n}" for reason, n in r["by_reason"].items() if n)
        print(f"  removed {r['count']} parcel(s) a guard found at fault ({why}): {r['mass_kg']:.3g} kg, "
              f"{100 * r['fraction_of_fed_mass']:.3g} % of the fed mass (events.npz removal_*)")
    sp = s.get("spread_pattern") or {}
    if "racetrack" in sp:
        widths = "; ".join(
            f"{driving}: " + ", ".join(f"{_fmt(at['working_width_m'], ' m')} at {key.removeprefix('cv_').removesuffix('pct').replace('_', '.')} %"
                                       for key, at in sp[driving].items() if isinstance(at, dict))
            for driving in ("to_and_fro", "racetrack"))
        print(f"  spread pattern ({sp['parcels']} parcels): working width at CV limit: {widths}")
    if sp.get("note"):
        print(f"  spread pattern: {sp['note']}")
