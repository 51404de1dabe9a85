"""Run options shared by ``spreader-mj sensitivity`` and ``spreader-mj fit`` (not a command itself)."""

from __future__ import annotations

import argparse
from pathlib import Path

from spreader_mj.config.params import SCENES, Config, ParameterError
from spreader_mj.study.evaluate import EVALUATIONS_DIR, SimulatorEvaluator
from spreader_mj.study.sweep import PRESETS, base_config
from spreader_mj.cli.common import add_config_arguments, overrides_from_sets


def add_run_arguments(p: argparse.ArgumentParser, *, tau_help: str, rpm_help: str) -> None:
    """``--scene --tau --rpm --duration --seed --preset --jobs --executor --scheduler --config --set``."""
    p.add_argument("--scene", choices=SCENES[1:], default="single",
                   help="scene of every simulation (default single: one disc, two-disc angles mirrored)")
    p.add_argument("--tau", metavar="VALUES", help=tau_help)
    p.add_argument("--rpm", metavar="VALUES", help=rpm_help)
    p.add_argument("--duration", type=float, default=None, help="simulated seconds per run (default 2.0)")
    p.add_argument("--seed", type=int, default=None,
                   help="seed of every simulation (default run.seed = 1): common random numbers across points")
    p.add_argument("--preset", choices=tuple(PRESETS), default="default",
                   help="as for `spreader-mj sweep` (default: drag on)")
    p.add_argument("--jobs", type=int, default=None, help="local worker processes (default: os.cpu_count())")
    p.add_argument("--executor", choices=("local", "dask"), default="local",
                   help="local process pool (default) or a Dask distributed cluster")
    p.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                   help="the Dask scheduler (with --executor dask); its workers must see --out at the same path")
    p.add_argument("--out", required=True, help="study directory; rerunning the same command resumes it")
    add_config_arguments(p)


def check_executor(args: argparse.Namespace) -> None:
    if args.jobs is not None and args.jobs < 1:
        raise ParameterError(f"--jobs = {args.jobs} is out of range; allowed: >= 1")
    if args.scheduler and args.executor != "dask":
        raise ParameterError("--scheduler is for --executor dask")
    if args.executor == "dask" and not args.scheduler:
        raise ParameterError("--executor dask needs --scheduler tcp://HOST:PORT")


def base_from_args(args: argparse.Namespace, **operation) -> Config:
    """preset ← --config ← --set ← --scene/--duration/--seed (and τ/speed given here); validated."""
    overrides = overrides_from_sets(args.set)
    run = {"scene": args.scene, "duration_s": args.duration, "seed": args.seed}
    overrides.setdefault("run", {}).update({k: v for k, v in run.items() if v is not None})
    for section, values in operation.items():
        overrides.setdefault(section, {}).update({k: v for k, v in values.items() if v is not None})
    return base_config(args.preset, args.config, overrides)


def simulator(args: argparse.Namespace, base: Config, *, render: bool = False, stream=None) -> SimulatorEvaluator:
    """The simulator evaluator writing its runs under ``--out``/evaluations."""
    return SimulatorEvaluator(base=base, out=Path(args.out) / EVALUATIONS_DIR, preset=args.preset,
                              executor=args.executor, jobs=args.jobs, scheduler=args.scheduler, render=render,
                              stream=stream,
                              arguments={k: v for k, v in vars(args).items() if k != "func"})
