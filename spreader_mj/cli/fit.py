"""``spreader-mj fit``: the parameter values that reproduce a real machine's measurements, with uncertainty."""

from __future__ import annotations

import argparse
import sys

from spreader_mj.config.params import ParameterError
from spreader_mj.study.evaluate import parse_ranges
from spreader_mj.study.sweep import RPM, TAU
from spreader_mj.study.fit import fit, prediction_conditions, read_measurements, write_fit
from spreader_mj.cli.common import parse_field_values
from spreader_mj.cli.study_options import add_run_arguments, base_from_args, check_executor, simulator


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "fit", help="fit parameters to measured results (optuna, noise-aware χ²), with uncertainty",
        description="Read the measured CSV (columns tau_deg, speed_rpm, metric, value, uncertainty; metric: a "
                    "summary.json dotted name whose unit is in its name; value: a number in that unit, or "
                    "@FILE.json, e.g. the output of `spreader-mj angle PHOTO --json`), simulate every measured "
                    "(τ, speed) per optuna trial as run directories OUT/evaluations/runs/tNNNN_tau…_rpm…/, "
                    "and minimise χ² = Σ (sim − value)² / (uncertainty² + the simulation's standard error²). "
                    "Each measured figure gets a quadratic response surface over the trials (its scatter: the "
                    "simulator's noise); the fitted values minimise χ² on those surfaces, their 1σ from its "
                    "curvature (Jacobian). Writes OUT/fit.json, fit.csv (residual per measurement, "
                    "predictions at the τ/speed not measured), trials.csv and fit.png. Rerunning the same "
                    "command resumes (complete runs are not simulated again). Exit 2 for bad input (nothing "
                    "written), 1 if any simulation failed.",
        epilog="Example: spreader-mj fit --measured photos.csv --set feed.landings_file= --vary "
               "feed.feed_phi_deg=80:110 --vary feed.feed_radius_m=0.05:0.11 --budget 60 --duration 1.5 "
               "--out fits/prototype (the feed point is the release box's: feed.landings_file = '' replaces "
               "the default landing set, which fixes it)")
    p.add_argument("--measured", metavar="FILE.csv", required=True, help="the measurements (see above)")
    p.add_argument("--vary", metavar="SECTION.FIELD=LO:HI", action="append", default=[], required=True,
                   help="a parameter to fit and its range, e.g. feed.feed_phi_deg=80:110 (repeatable)")
    p.add_argument("--budget", type=int, required=True,
                   help="number of simulations: trials × measured conditions + the final runs")
    p.add_argument("--batch", type=int, default=1, help="trials evaluated together (default 1; their runs "
                                                         "go in parallel with the conditions')")
    add_run_arguments(p, tau_help="τ values to predict at besides the measured ones (a list or range); "
                                  "predictions: every τ × every speed not measured",
                      rpm_help="speeds to predict at besides the measured ones")
    p.set_defaults(func=run_fit_command)


def run_fit_command(args: argparse.Namespace) -> int:
    check_executor(args)
    if args.batch < 1:
        raise ParameterError(f"--batch = {args.batch} is out of range; allowed: >= 1")
    taus = parse_field_values(args.tau, flag="--tau", key=TAU) if args.tau else []
    rpms = parse_field_values(args.rpm, flag="--rpm", key=RPM) if args.rpm else []
    base = base_from_args(args)
    factors = parse_ranges(args.vary, base)
    measurements = read_measurements(args.measured)
    for m in measurements:  # every condition must be a valid run before anything runs
        base.replace(geometry={"tau_deg": m.tau_deg}, operation={"speed_rpm": m.speed_rpm})
    predict = prediction_conditions(measurements, taus=taus, rpms=rpms)
    evaluator = simulator(args, base, render=any(m.metric.startswith("fan_image.") for m in measurements),
                          stream=sys.stderr)
    result = fit(measurements=measurements, factors=factors, budget=args.budget, evaluator=evaluator,
                 predict=predict, seed=base.run.seed, batch=args.batch,
                 progress=lambda line: print(f"fit: {line}", file=sys.stderr, flush=True))
    written = write_fit(result, args.out, description={
        "measured_file": str(args.measured), "scene": base.run.scene, "duration_s": base.run.duration_s,
        "seed": base.run.seed, "preset": args.preset, "failed_runs": sorted(evaluator.failures)})
    print(f"fit ({len(result.trials)} trials, {result.simulations} simulations of budget {args.budget}) written "
          f"to {args.out}/: {', '.join(p.name for p in written)}")
    for f in result.factors:
        print(f"  {f.key} = {result.values[f.key]:.5g} ± {result.uncertainties[f.key]:.2g} "
              "(1σ from the response surfaces' Jacobian)")
    print(f"  χ² = {result.chi2_min:.3g} for {result.dof} degrees of freedom")
    for r in result.residuals:
        print(f"  τ {r['tau_deg']:g}° {r['speed_rpm']:g} rpm {r['metric']}: measured {r['measured']:.4g} ± "
              f"{r['uncertainty']:.2g}, simulated {r['simulated']:.4g}, pull {r['pull']:+.2f}")
    for r in result.predictions:
        print(f"  predicted at τ {r['tau_deg']:g}° {r['speed_rpm']:g} rpm (not measured) {r['metric']}: "
              f"{r['simulated']:.4g}")
    if evaluator.failures:
        for name, f in sorted(evaluator.failures.items()):
            print(f"  failed: {name}: {f.get('reason')}: {f.get('message')}", file=sys.stderr)
        return 1
    return 0
