"""Wall time of the full machine against the dual scene fed from its measurement.

    python tools/bench_full.py [--fill 2.0] [--open 2.0] [--end 6.5] [--dual-duration S] [--out DIR]
                               [--inlet landings|patch] [--timing steady|measured] [--set SECTION.FIELD=VALUE ...]

1. A ``full`` run with the study's phase times (fill 0-2 s at 6 kg/s behind
   the closed baffle, throw 2-6.5 s) through :func:`spreader_mj.study.jobs.run_job`;
   its wall time split into fill and throw, each into the hopper's model, the
   unit's model and the rest (from ``feed_measured.json``'s ``cost``).
2. ``spreader-mj feed`` on it (by default the inlet that draws from the
   measured arrival states, ``feed_landings.npz``, at a steady rate; ``--timing
   measured`` replays them, ``--inlet patch`` uses the square patch), and a
   ``dual`` run fed with those settings for the same throw time
   (``--dual-duration`` to shorten it).
3. Both runs' exit speed, fan angles and throw distance side by side.

Shorter phase times via the flags (e.g. ``--fill 0.5 --open 0.5 --end 1.5``).
Writes ``DIR/bench_full.json`` and both run directories under ``DIR``. The
figures depend on the machine and its load: run it on a quiet one and say
which (``os.getloadavg`` is recorded).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

from spreader_mj.cli.common import overrides_from_sets
from spreader_mj.sim.hopper import ARRIVALS_FILE, feed_settings, resampled_feed_settings
from spreader_mj.study.jobs import RunFailed, run_job
from spreader_mj.config.params import Config


def _figures(summary: dict) -> dict:
    fan = summary["fan_particles"]
    return {"exit_speed_mps": summary["exit_speed_mps"], "throw_distance_m": summary["throw_distance_m"],
            "inner_edge_deg": fan.get("inner_edge_deg"), "outer_edge_deg": fan.get("outer_edge_deg"),
            "scattering_angle_deg": fan.get("scattering_angle_deg"),
            "overall_scattering_angle_deg": fan.get("overall_scattering_angle_deg"),
            "overlap_separation_deg": fan.get("overlap_separation_deg"), "fan_particles": fan.get("particles"),
            "nx_inner_edge_deg": (fan.get("nx") or {}).get("inner_edge_deg"),
            "nx_outer_edge_deg": (fan.get("nx") or {}).get("outer_edge_deg")}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--fill", type=float, default=2.0, help="fill time (s); generation at feed.feed_rate_kgps")
    p.add_argument("--open", type=float, default=2.0, help="baffle opening time (s)")
    p.add_argument("--end", type=float, default=6.5, help="end of the full run (s)")
    p.add_argument("--dual-duration", type=float, default=None, help="dual run length (default end - open)")
    p.add_argument("--tau", type=float, default=80.0)
    p.add_argument("--out", default="runs/bench_full", help="directory for both runs and bench_full.json")
    p.add_argument("--inlet", choices=["landings", "patch"], default="landings",
                   help="the dual's inlet: the measured arrival states (default) or the square patch")
    p.add_argument("--timing", choices=["steady", "measured"], default="steady",
                   help="feed.landings_timing of the landing-set inlet")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                   help="override a parameter of both runs (repeatable)")
    args = p.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    sets = overrides_from_sets(args.set)
    base = Config().replace(geometry={"tau_deg": args.tau}, **sets)
    full_cfg = base.replace(run={"scene": "full", "duration_s": args.end},
                            hopper={"fill_time_s": args.fill, "baffle_open_time_s": args.open})
    load0 = os.getloadavg()
    w0 = time.perf_counter()
    full = run_job(full_cfg, out / "full")
    full_wall = time.perf_counter() - w0
    measured = json.loads((out / "full" / "feed_measured.json").read_text())
    if args.inlet == "patch":
        settings = feed_settings(measured, full_cfg)
    else:
        settings = resampled_feed_settings(measured, str((out / "full" / ARRIVALS_FILE).resolve()),
                                           timing=args.timing)
    dual_s = args.dual_duration if args.dual_duration is not None else args.end - args.open
    dual_cfg = base.replace(run={"scene": "dual", "duration_s": dual_s}, feed=settings)
    w0 = time.perf_counter()
    try:
        dual, stopped = run_job(dual_cfg, out / "dual"), None
    except RunFailed as exc:  # a guard stopped it: report the full run and the stop, not a traceback
        dual, stopped = None, str(exc)
    dual_wall = time.perf_counter() - w0
    phases = measured["cost"]["phases"]
    report = {
        "machine": {"node": platform.node(), "cpus": os.cpu_count(), "loadavg_before": load0,
                    "loadavg_after": os.getloadavg()},
        "full": {"phase_times_s": {"fill": [0.0, args.fill], "open": args.open, "end": args.end},
                 "wall_s": full_wall, "timings_s": full["timings_s"], "phases": phases,
                 "hopper_parcels": measured["layout"]["generated"],
                 "hopper_steps": measured["cost"]["hopper_steps"],
                 "unit_steps": full["solver_checks"]["mujoco_steps"],
                 "pool_size": full["solver_checks"]["pool_size"],
                 "steady_outlet_flow_kgps": measured["steady"]["flow_kgps_mean"],
                 "onto_unit_kgps": measured["onto_unit_kgps"],
                 "mass_balance_kg": measured["mass_balance_kg"], "figures": _figures(full)},
        "feed_settings": settings,
        "dual": ({"duration_s": dual_s, "wall_s": dual_wall, "stopped": stopped} if dual is None else
                 {"duration_s": dual_s, "wall_s": dual_wall, "timings_s": dual["timings_s"],
                  "unit_steps": dual["solver_checks"]["mujoco_steps"], "figures": _figures(dual)}),
    }
    (out / "bench_full.json").write_text(json.dumps(report, indent=2))
    print(f"full  ({args.fill:g} s fill, open {args.open:g} s, to {args.end:g} s): {full_wall:7.1f} s wall, "
          f"{measured['layout']['generated']} hopper parcels, pool {full['solver_checks']['pool_size']}")
    for name, ph in phases.items():
        print(f"  {name:5s}: {ph['loop_wall_s']:7.1f} s  (hopper model {ph['hopper_mujoco_wall_s']:6.1f} s / "
              f"{ph['hopper_steps']} steps, unit model {ph['unit_mujoco_wall_s']:6.1f} s / {ph['unit_steps']} steps)")
    print(f"  build {full['timings_s']['build_s']:.1f} s, flight {full['timings_s']['flight_s']:.1f} s; "
          f"steady outlet flow {measured['steady']['flow_kgps_mean']} kg/s, onto unit {measured['onto_unit_kgps']} kg/s")
    if dual is None:
        print(f"dual  ({dual_s:g} s, fed from the measurement): STOPPED after {dual_wall:.1f} s wall: {stopped}")
    else:
        print(f"dual  ({dual_s:g} s, fed from the measurement): {dual_wall:7.1f} s wall "
              f"(unit model {dual['timings_s']['mujoco_s']:.1f} s / {dual['solver_checks']['mujoco_steps']} steps)")
    print("feed settings:", settings)
    for name, s in (("full", full), ("dual", dual)):
        if s is None:
            continue
        f = _figures(s)
        v = f["exit_speed_mps"]
        print(f"  {name}: exit speed {v['mean']} (p5 {v['p5']}, p95 {v['p95']}, {v['parcels']} parcels); "
              f"fan px inner {f['inner_edge_deg']} outer {f['outer_edge_deg']}; nx inner {f['nx_inner_edge_deg']} "
              f"outer {f['nx_outer_edge_deg']}; throw p95 {f['throw_distance_m']['p95']}")
    print(f"written to {out / 'bench_full.json'} (load average {load0[0]:.1f} before, {os.getloadavg()[0]:.1f} after)")
    return 0 if dual is not None else 3


if __name__ == "__main__":
    raise SystemExit(main())
