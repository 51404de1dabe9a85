"""``spreader-mj model``: write the MJCF of a scene for each τ."""

from __future__ import annotations

import argparse
from pathlib import Path

from spreader_mj.machine.model import build_spec, model_filename, write_model
from spreader_mj.config.params import SCENES
from spreader_mj.cli.common import add_config_arguments, config_from_args, parse_field_values


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "model", help="write the MJCF model of a scene",
        description="Build a scene with mujoco.MjSpec and write models/spreader_<scene>_tau<τ>.xml, "
                    "which plain MuJoCo (and its viewer) loads; reset to keyframe 'spinning' the discs "
                    "run at the set speed.")
    p.add_argument("--tau", default="80", help="blade–disc angle(s) in degrees: 80, 65,80 or 65:90:5")
    p.add_argument("--scene", choices=SCENES, default="dual")
    p.add_argument("--rpm", type=float, default=None, help="disc speed (default 700)")
    p.add_argument("--out", default="models", help="output directory (default models/)")
    p.add_argument("--no-pool", dest="pool", action="store_false",
                   help="leave the particle pool and its contact pairs out: the machine alone, for the viewer "
                        "(writes spreader_<scene>_nopool_tau<τ>.xml)")
    add_config_arguments(p)
    p.set_defaults(func=run_model)


def run_model(args: argparse.Namespace) -> int:
    taus = parse_field_values(args.tau, flag="--tau", key="geometry.tau_deg")
    configs = [config_from_args(args, geometry={"tau_deg": t}, operation={"speed_rpm": args.rpm},
                                run={"scene": args.scene}) for t in taus]
    for config in configs:
        spec, pool = build_spec(config, pool=args.pool)
        path = write_model(spec, Path(args.out) / model_filename(args.scene, config.geometry.tau_deg, pool=args.pool))
        print(f"wrote {path} ({pool.size} pool particles)")
    return 0
