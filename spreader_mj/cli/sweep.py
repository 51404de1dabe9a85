"""``spreader-mj sweep``: a grid of runs over τ, speed and any other parameter, in parallel."""

from __future__ import annotations

import argparse
import math
import sys

from spreader_mj.config.params import SCENES, ParameterError
from spreader_mj.config.rules import Bounds, out_of_range
from spreader_mj.study.sweep import PRESET_NOTES, PRESETS, RPM, TAU, Sweep, base_config, parse_vary, run_sweep
from spreader_mj.cli.common import (add_config_arguments, check_feeds_in_time, check_output_location,
                                    overrides_from_sets, parse_field_values)


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "sweep", help="run a grid of simulations (τ × speed × repeats) in parallel, resumably",
        description="Expand the grid, run every point as a run directory sweeps/NAME/runs/tau80_rpm700_r0/ "
                    "(repeat r uses seed run.seed + r) in parallel worker processes or on a Dask cluster, "
                    "and write summary.csv (one row per run), curves.csv (mean, std, n and numerical error "
                    "per grid point), failures.json, sweep.json and plots/*.png. Running the same command "
                    "again skips complete runs and redoes the rest. Exit code 0 if every run succeeded, "
                    "1 if any failed or did not finish, 2 for bad parameters, 130 when interrupted (Ctrl-C: no new run "
                    "starts, the CSVs are written as they stand).",
        epilog="Presets: " + "; ".join(f"{k}: {v}" for k, v in PRESET_NOTES.items())
               + ". Precedence: preset < --config < --set < flags < the grid.")
    p.add_argument("--tau", metavar="VALUES", help="blade–disc angles τ in degrees: a list 65,80 or a range "
                                                   "65:90:5 (default: the configured τ)")
    p.add_argument("--rpm", metavar="VALUES", help="disc speeds: a list 500,700,900 or a range 500:900:200 "
                                                   "(default: the configured speed)")
    p.add_argument("--vary", metavar="SECTION.FIELD=VALUES", action="append", default=[],
                   help="another grid axis, e.g. --vary contact.steel_friction=0.1,0.2 (repeatable)")
    p.add_argument("--scene", choices=SCENES[1:], default=None, help="override the preset's scene")
    p.add_argument("--repeats", type=int, default=1, help="runs per grid point, seeds run.seed + 0, 1, … (default 1)")
    p.add_argument("--duration", type=float, default=None, help="simulated seconds per run (default 2.0)")
    p.add_argument("--seed", type=int, default=None, help="seed of repeat 0 (default: run.seed = 1)")
    p.add_argument("--out", required=True, help="sweep directory, e.g. sweeps/NAME")
    p.add_argument("--preset", choices=tuple(PRESETS), default="default",
                   help="; ".join(f"{name}: {note}" for name, note in PRESET_NOTES.items()))
    p.add_argument("--jobs", type=int, default=None, help="local worker processes (default: os.cpu_count())")
    p.add_argument("--executor", choices=("local", "dask"), default="local",
                   help="local process pool (default) or a Dask distributed cluster")
    p.add_argument("--scheduler", metavar="tcp://HOST:PORT", help="the Dask scheduler (with --executor dask); "
                   "workers that do not see --out return each run directory packed and checksummed")
    p.add_argument("--render", action="store_true", help="render each run's long exposure (measured), photo and snapshot")
    p.add_argument("--rerun", action="store_true", help="write a Rerun recording per run")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    add_config_arguments(p)
    p.set_defaults(func=run_sweep_command)


def axes_from_args(args: argparse.Namespace) -> dict[str, list]:
    axes = {}
    if args.tau is not None:
        axes[TAU] = parse_field_values(args.tau, flag="--tau", key=TAU)
    if args.rpm is not None:
        axes[RPM] = parse_field_values(args.rpm, flag="--rpm", key=RPM)
    for key, values in parse_vary(args.vary).items():
        if key in axes:
            raise ParameterError(f"--vary {key} repeats --{'tau' if key == TAU else 'rpm'}; give it once")
        axes[key] = values
    return axes


def run_sweep_command(args: argparse.Namespace) -> int:
    jobs = Bounds(1, math.inf, hi_inclusive=False)
    if args.jobs is not None and not jobs.contains(args.jobs):
        raise out_of_range("--jobs", args.jobs, jobs.text())
    if args.scheduler and args.executor != "dask":
        raise ParameterError("--scheduler is for --executor dask")
    check_output_location(args.out)
    overrides = overrides_from_sets(args.set)
    for section, values in {"run": {"scene": args.scene, "duration_s": args.duration, "seed": args.seed}}.items():
        overrides.setdefault(section, {}).update({k: v for k, v in values.items() if v is not None})
    base = base_config(args.preset, args.config, overrides)
    sweep = Sweep.plan(args.out, base, axes_from_args(args), repeats=args.repeats, preset=args.preset,
                       render=args.render, rerun=args.rerun)
    for config in sweep.configs.values():
        check_feeds_in_time(config)
    results = run_sweep(sweep, executor=args.executor, jobs=args.jobs, scheduler=args.scheduler,
                        plots=not args.no_plots,
                        arguments={k: v for k, v in vars(args).items() if k != "func"})
    counts = results.counts()
    print(f"sweep written to {sweep.out}/: {counts['ok']} ok, {counts['failed']} failed "
          f"of {len(sweep.runs)} runs (summary.csv, curves.csv, failures.json, sweep.json"
          f"{'' if args.no_plots else ', plots/'})")
    if counts["failed"]:
        for f in results.failures():
            print(f"  failed: {f['run']}: {f.get('reason')}: {f.get('message')}", file=sys.stderr)
    return 0 if counts["failed"] == counts["interrupted"] == counts["pending"] == 0 else 1
