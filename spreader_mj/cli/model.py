"""``spreader-mj model``: write the MJCF of a scene for each τ."""

from __future__ import annotations

import argparse
from pathlib import Path

from spreader_mj.machine.model import build_spec, model_filename, write_model
from spreader_mj.config.params import SCENES, Config, ParameterError, to_dict
from spreader_mj.study.sweep import format_value
from spreader_mj.cli.common import add_config_arguments, check_output_location, config_from_args, parse_field_values


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "model", help="write the MJCF model of a scene",
        description="Build a scene with mujoco.MjSpec and write models/spreader_<scene>_tau<τ>.xml, "
                    "which plain MuJoCo (and its viewer) loads; reset to keyframe 'spinning' the discs "
                    "run at the set speed. Every parameter that differs from its default (--rpm, --config, "
                    "--set) is added to the name, e.g. spreader_full_tau80_housingtrue.xml.")
    defaults = Config()
    p.add_argument("--tau", default=None,
                   help=f"blade–disc angle(s) in degrees: 80, 65,80 or 65:90:5 (default: geometry.tau_deg, "
                        f"{defaults.geometry.tau_deg:g})")
    p.add_argument("--scene", choices=SCENES, default="dual", help="what the model holds (default: dual)")
    p.add_argument("--rpm", type=float, default=None,
                   help=f"disc speed of the keyframe 'spinning' (default: operation.speed_rpm, "
                        f"{defaults.operation.speed_rpm:g})")
    p.add_argument("--out", default="models", help="output directory (default: models)")
    p.add_argument("--force", action="store_true", help="replace model files that exist (default: refuse)")
    p.add_argument("--no-pool", dest="pool", action="store_false",
                   help="leave the particle pool and its contact pairs out: the machine alone, for the viewer "
                        "(writes spreader_<scene>_nopool_tau<τ>.xml; default: with the pool)")
    add_config_arguments(p)
    p.set_defaults(func=run_model)


def settings_filename(config: Config, *, pool: bool) -> str:
    """``spreader_<scene>[_nopool]_tau<τ>.xml``, with ``_<field><value>`` before ``.xml`` for each other
    parameter off its default, so that models of different settings do not overwrite each other."""
    stem = model_filename(config.run.scene, config.geometry.tau_deg, pool=pool).removesuffix(".xml")
    made, default = to_dict(config), to_dict(Config())
    for section, fields in made.items():
        for field, value in fields.items():
            if section in ("run", "geometry") and field in ("scene", "tau_deg", "seed", "duration_s"):
                continue  # in the name already, or not part of a model
            if not pool and (section, field) == ("feed", "pool_size"):
                continue  # no pool in the file
            if value != default[section][field]:
                stem += f"_{field}{format_value(value)}"
    return stem + ".xml"


def run_model(args: argparse.Namespace) -> int:
    check_output_location(args.out)
    taus = ([None] if args.tau is None else  # None: the --config/--set value
            parse_field_values(args.tau, flag="--tau", key="geometry.tau_deg"))
    configs = [config_from_args(args, geometry={"tau_deg": t}, operation={"speed_rpm": args.rpm},
                                run={"scene": args.scene}) for t in taus]
    paths = [Path(args.out) / settings_filename(config, pool=args.pool) for config in configs]
    existing = [str(p) for p in paths if p.exists()]
    if existing and not args.force:
        raise ParameterError(f"--out {args.out} already holds {', '.join(existing)}; pass --force to replace")
    for config, path in zip(configs, paths):
        spec, pool = build_spec(config, pool=args.pool)
        write_model(spec, path)
        print(f"wrote {path} ({pool.size} pool particles)")
    return 0
