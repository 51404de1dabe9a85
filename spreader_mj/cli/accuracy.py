"""``spreader-mj accuracy``: numerical error against the reference and against run time.

Sweeps the time step (4e-4 … 2.5e-5 s), integrator (Euler, implicitfast, RK4),
friction cone, solver and speculative contacts, and the friction time constant
(calibrated 3.5·dt and a soft 100·dt). For the single particle on a blade it
reports the error of exit speed, direction and blade-frame velocity against the
reference solution; for a 0.3 s single-disc jet, the jet figures against the
most refined run. Writes CSV files, ``accuracy.png``, ``accuracy.md``,
``numerical_error.json`` and ``study.json`` to ``--out``; ``--install`` also
replaces the package's ``numerical_error.json`` (what run summaries read).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from spreader_mj.config.files import write_atomic
from spreader_mj.config.params import INTEGRATORS, ParameterError, Solver
from spreader_mj.config.rules import Bounds, allowed, field_bounds, out_of_range
from spreader_mj.cli.common import add_config_arguments, check_output_location, config_from_args
from spreader_mj.config.values import parse_values


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "accuracy", help="numerical error against the reference and against run time",
        description=__doc__.split("\n\n", 1)[1])
    p.add_argument("--quick", action="store_true",
                   help="fewer settings, three starts, one seed per jet setting (~1 min instead of ~10)")
    p.add_argument("--out", default="accuracy", help="output directory (default ./accuracy)")
    p.add_argument("--no-jet", action="store_true", help="only the single-particle study")
    p.add_argument("--install", action="store_true",
                   help="copy numerical_error.json into the package so run summaries carry it")
    p.add_argument("--timesteps", metavar="VALUES", help="only these time steps, e.g. 1e-4,5e-5")
    p.add_argument("--integrators", metavar="NAMES", help="only these integrators, e.g. implicitfast,RK4")
    p.add_argument("--jet-duration", type=float, default=None,
                   help="simulated seconds of each jet run (default 0.3)")
    p.add_argument("--verbose", action="store_true", help="print every setting as it is measured")
    add_config_arguments(p)
    p.set_defaults(func=run_accuracy)


def run_accuracy(args: argparse.Namespace) -> int:
    from spreader_mj.study import accuracy
    from spreader_mj.study.summary import NUMERICAL_ERROR_FILE

    config = config_from_args(args)
    check_output_location(args.out)  # before a study of minutes
    say = (lambda text: print(text, file=sys.stderr, flush=True)) if args.verbose else None
    timesteps = (parse_values(args.timesteps, name="--timesteps", bounds=field_bounds(Solver, "timestep_s"))
                 if args.timesteps else None)
    integrators = None
    if args.integrators:
        integrators = [x.strip() for x in args.integrators.split(",") if x.strip()]
        bad = [x for x in integrators if x not in INTEGRATORS]
        if bad or not integrators:
            raise ParameterError(f"--integrators = {args.integrators!r}; allowed: {allowed(Solver, 'integrator')} "
                                 f"(comma-separated)")
    duration = accuracy.JET_DURATION_S if args.jet_duration is None else args.jet_duration
    jet_bounds = Bounds(0.05, 10.0)
    if not jet_bounds.contains(duration):
        raise out_of_range("--jet-duration", duration, jet_bounds.text())
    study = accuracy.run_study(config, quick=args.quick, jet=not args.no_jet, progress=say,
                               timesteps=timesteps, integrators=integrators, jet_duration_s=duration)
    out = Path(args.out)
    accuracy.write_outputs(study, out)
    text = accuracy.markdown_comparison(accuracy.reference_comparison(config), config) + "\n" + accuracy.markdown(study)
    write_atomic(out / "accuracy.md", text)
    print(text)
    if args.install:
        write_atomic(NUMERICAL_ERROR_FILE, (out / "numerical_error.json").read_bytes())
        print(f"installed {NUMERICAL_ERROR_FILE}")
    print(f"wrote {out}/particle.csv, sphere.csv, jet.csv, jet_runs.csv, accuracy.png, accuracy.md, "
          f"numerical_error.json, study.json")
    return 0
