"""``spreader-mj reference``: the single-particle reference solution (SPEC §4.1) per τ.

For each blade angle τ a particle starts at rest on the blade of the +x disc and
is integrated (DOP853, tight tolerances, :mod:`spreader_mj.study.reference`) to its
exit from the blade or to ``--t-end``; the command prints its state there.
"""

from __future__ import annotations

import argparse
import json
import math
import sys

from spreader_mj.cli.common import add_config_arguments, config_from_args
from spreader_mj.config.params import Contact, Geometry, Operation, ParameterError
from spreader_mj.config.rules import Bounds, field_bounds
from spreader_mj.config.values import parse_values
from spreader_mj.study.reference import (DETACH_RULES, PHI0_BOUNDS, T_END_BOUNDS, BladeProblem, euler_dt_bounds,
                                         check_start, particle_radius_bounds, solve_euler, solve_reference)

_START_FLAGS = {"r0_m": "--r0-m (default feed.feed_radius_m)", "height0_m": "--height0-m",
                "phi0_deg": "--phi0-deg", "t_end_s": "--t-end"}


def _one(text: str | None, *, name: str, bounds: Bounds = Bounds()) -> float | None:
    if text is None:
        return None
    values = parse_values(text, name=name, bounds=bounds)
    if len(values) != 1 or ("," in str(text)) or (":" in str(text)):
        raise ParameterError(f"{name} = {text!r}: expected a single number")
    return values[0]


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "reference", help="single-particle reference solution on the blade, per τ",
        description="Integrate the study's single-particle problem (SPEC §4.1) on the +x disc "
                    "with DOP853 and event location: a particle at rest on the blade, under gravity, "
                    "centrifugal and Coriolis forces, blade and face contact with Coulomb friction. "
                    "Prints, for each τ, the state at exit from the blade or at --t-end. "
                    "World axes are the SPEC's with the disc centre at the origin.")
    p.add_argument("--tau", default=None,
                   help="blade–disc angle(s) τ in degrees, in (0, 180): 80, 65,80 or 65:90:5 "
                        "(default: the config's, 80)")
    p.add_argument("--rpm", default=None, help="disc speed in rpm (default: the config's, 700)")
    p.add_argument("--r0-m", default=None,
                   help="start radius along the blade root line (default: the config's feed radius, 0.08)")
    p.add_argument("--height0-m", default="0.02",
                   help="start height up the blade plane from the face (default 0.02, SPEC §5)")
    p.add_argument("--phi0-deg", default=None,
                   help="face angle of the blade at t = 0, 0° top, 90° far side "
                        "(default: the config's feed angle, 95)")
    p.add_argument("--t-end", default="0.025", help="end time in s (default 0.025, the study's)")
    p.add_argument("--friction", default=None,
                   help="Coulomb friction of blade and face (default: contact.steel_friction, 0.11)")
    p.add_argument("--radius-m", default="0",
                   help="particle radius in m; 0 (default) is the study's point mass, > 0 a sphere "
                        "that may roll or slip")
    p.add_argument("--detach", choices=DETACH_RULES, default="exit",
                   help="when the blade would have to pull: exit (default, the study's rule) or fly "
                        "free until the particle comes back to the blade")
    p.add_argument("--euler-dt", default=None,
                   help="also run the study's explicit Euler scheme with this fixed step (s) and "
                        "report it under the key 'euler' (and its differences under 'euler_error')")
    add_config_arguments(p)
    p.add_argument("--json", action="store_true", help="print a JSON list instead of a table")
    p.set_defaults(func=run_reference)


def _solve_all(args: argparse.Namespace) -> list[dict]:
    rpm = _one(args.rpm, name="--rpm", bounds=field_bounds(Operation, "speed_rpm"))
    friction = _one(args.friction, name="--friction", bounds=field_bounds(Contact, "steel_friction"))
    base = config_from_args(args, operation={"speed_rpm": rpm},  # validates every config field
                            contact={"steel_friction": friction})
    taus = ([base.geometry.tau_deg] if args.tau is None else
            parse_values(args.tau, name="--tau", bounds=field_bounds(Geometry, "tau_deg")))
    g = base.geometry
    radius = _one(args.radius_m, name="--radius-m", bounds=particle_radius_bounds(g.blade_height_m))
    r0 = _one(args.r0_m, name="--r0-m")
    r0 = base.feed.feed_radius_m if r0 is None else r0
    height0 = _one(args.height0_m, name="--height0-m")
    phi0 = _one(args.phi0_deg, name="--phi0-deg", bounds=PHI0_BOUNDS)
    phi0 = base.feed.feed_phi_deg if phi0 is None else phi0
    t_end = _one(args.t_end, name="--t-end", bounds=T_END_BOUNDS)
    euler_dt = _one(getattr(args, "euler_dt", None), name="--euler-dt", bounds=euler_dt_bounds(t_end))
    rows = []
    for tau in taus:
        config = base.replace(geometry={"tau_deg": tau})
        problem = BladeProblem.from_config(config, particle_radius_m=radius, detach=args.detach)
        check_start(problem, r0_m=r0, height0_m=height0, phi0_deg=phi0, t_end_s=t_end, labels=_START_FLAGS)
        result = solve_reference(problem, r0_m=r0, height0_m=height0, phi0_deg=phi0, t_end_s=t_end)
        row = {"tau_deg": float(tau), **result.to_dict()}
        if euler_dt is not None:
            euler = solve_euler(problem, r0_m=r0, height0_m=height0, phi0_deg=phi0, t_end_s=t_end,
                                dt_s=euler_dt).to_dict()
            row["euler"] = {"dt_s": euler_dt, **euler}
            row["euler_error"] = {
                "t_s": euler["t_s"] - row["t_s"],
                "v_abs_speed_mps": euler["v_abs_speed_mps"] - row["v_abs_speed_mps"],
                "v_abs_world_mps": math.dist(euler["v_abs_world_mps"], row["v_abs_world_mps"]),
            }
        rows.append(row)
    return rows


def _table(rows: list[dict], args: argparse.Namespace) -> str:
    head = (f"{'tau':>6} {'t_s':>9} {'exit':>12} {'|v_abs|':>8} {'v_x2':>8} {'v_y2':>8} {'v_z2':>8} "
            f"{'r_m':>7} {'s_m':>7}")
    lines = ["single-particle reference on the +x disc (v_rel along blade axes x2 y2 z2, m/s; "
             "|v_abs| absolute speed)", head]
    for row in rows:
        vx, vy, vz = row["v_rel_blade_mps"]
        lines.append(f"{row['tau_deg']:6.2f} {row['t_s']:9.6f} {row['exit_reason']:>12} "
                     f"{row['v_abs_speed_mps']:8.3f} {vx:8.3f} {vy:8.3f} {vz:8.3f} "
                     f"{row['radius_m']:7.4f} {row['height_m']:7.4f}")
        if "euler" in row:
            e, d = row["euler"], row["euler_error"]
            lines.append(f"{'':6} Euler dt = {e['dt_s']:g} s: t_s {e['t_s']:.6f} ({e['exit_reason']}), "
                         f"|v_abs| {e['v_abs_speed_mps']:.3f}; error |dv_abs| = {d['v_abs_world_mps']:.2e} m/s, "
                         f"dt_exit = {d['t_s']:.2e} s")
    return "\n".join(lines)


def run_reference(args: argparse.Namespace) -> int:
    try:
        rows = _solve_all(args)
    except ParameterError as exc:
        print(f"spreader-mj reference: error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(rows, indent=2) if args.json else _table(rows, args))
    return 0
