"""``spreader-mj sensitivity``: which parameter moves which summary.json metric, and by how much (SALib)."""

from __future__ import annotations

import argparse
import sys

from spreader_mj.config.params import ParameterError
from spreader_mj.study.evaluate import parse_ranges
from spreader_mj.study.sweep import RPM, TAU
from spreader_mj.study.sensitivity import METHODS, run_study, write_study
from spreader_mj.cli.common import parse_field_values
from spreader_mj.cli.study_options import add_run_arguments, base_from_args, check_executor, simulator


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "sensitivity", help="global sensitivity of metrics to parameters (Morris or Sobol', SALib)",
        description="Sample the --vary ranges with SALib (Morris trajectories or a Saltelli design), simulate "
                    "every point as a run directory OUT/evaluations/runs/eNNNN/ through the sweep's executors, "
                    "and write OUT/sensitivity.csv (Morris: mu_star with its 95 %% interval, mu, sigma; Sobol': "
                    "S1 and ST with 95 %% intervals), design.csv, sensitivity.json and sensitivity.png "
                    "(μ*–σ or S1/ST bars). Rerunning the same command skips complete runs. Exit 2 for bad input "
                    "(nothing written), 1 if any simulation failed.",
        epilog="Example: spreader-mj sensitivity --set feed.landings_file= --vary feed.feed_phi_deg=85:105 --vary "
               "contact.steel_friction=0.11:0.7 --metric fan_particles.inner_edge_deg --metric throw_distance_m.p95 "
               "--method morris --budget 30 --duration 1.5 --out studies/feed (the feed point is the release "
               "box's: feed.landings_file = '' replaces the default landing set, which fixes it)")
    p.add_argument("--vary", metavar="SECTION.FIELD=LO:HI", action="append", default=[], required=True,
                   help="a parameter and its range, e.g. feed.feed_phi_deg=85:105 (repeatable)")
    p.add_argument("--metric", metavar="NAME", action="append", default=[], required=True,
                   help="a summary.json figure by its dotted name, e.g. fan_particles.inner_edge_deg (repeatable)")
    p.add_argument("--method", choices=METHODS, default="morris", help="morris (default) or sobol")
    p.add_argument("--budget", type=int, required=True, help="number of simulations")
    add_run_arguments(p, tau_help="blade–disc angle τ of every run (one value; default: the configured τ)",
                      rpm_help="disc speed of every run (one value; default: the configured speed)")
    p.set_defaults(func=run_sensitivity_command)


def _one(text: str | None, *, flag: str, key: str) -> float | None:
    if text is None:
        return None
    values = parse_field_values(text, flag=flag, key=key)
    if len(values) != 1:
        raise ParameterError(f"{flag} = {text!r}: a sensitivity study runs at one value")
    return values[0]


def run_sensitivity_command(args: argparse.Namespace) -> int:
    check_executor(args)
    tau = _one(args.tau, flag="--tau", key=TAU)
    rpm = _one(args.rpm, flag="--rpm", key=RPM)
    base = base_from_args(args, geometry={"tau_deg": tau}, operation={"speed_rpm": rpm})
    factors = parse_ranges(args.vary, base)
    evaluator = simulator(args, base, render=any(m.startswith("fan_image.") for m in args.metric),
                          stream=sys.stderr)
    study = run_study(method=args.method, factors=factors, metrics=args.metric, budget=args.budget,
                      evaluator=evaluator, seed=base.run.seed)
    subtitle = (f"scene {base.run.scene}, τ {base.geometry.tau_deg:g}°, {base.operation.speed_rpm:g} rpm, "
                f"{base.run.duration_s:g} s, {len(study.X)} simulations")
    written = write_study(study, args.out, subtitle=subtitle,
                          description={"scene": base.run.scene, "tau_deg": base.geometry.tau_deg,
                                       "speed_rpm": base.operation.speed_rpm, "duration_s": base.run.duration_s,
                                       "seed": base.run.seed, "preset": args.preset,
                                       "failed_runs": sorted(evaluator.failures)})
    print(f"sensitivity ({args.method}, {len(study.X)} simulations of budget {args.budget}) written to "
          f"{args.out}/: {', '.join(p.name for p in written)}")
    for ind in study.indices:
        key = "mu_star" if args.method == "morris" else "ST"
        ranked = sorted(ind.rows, key=lambda r: -(r[key] if r[key] == r[key] else -1))
        print(f"  {ind.metric}: " + ", ".join(f"{r['parameter']} {r[key]:.3g}" for r in ranked))
    if evaluator.failures:
        for name, f in sorted(evaluator.failures.items()):
            print(f"  failed: {name}: {f.get('reason')}: {f.get('message')}", file=sys.stderr)
        return 1
    return 0
