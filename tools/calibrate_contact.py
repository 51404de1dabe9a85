"""Measure the contact model in small probe scenes and print measured vs target.

    python tools/calibrate_contact.py [--quick] [--config FILE] [--section NAME ...]

Every probe is built from the model's own contact settings
(:mod:`spreader_mj.study.calibration`). Sections (all by default):

``restitution``  normal restitution, steel / particle–particle / soil, 1–30 m/s,
                 1.25–25 mm spheres, min–max over where in a step the contact falls
``oblique``      impacts at 15–80° from the normal vs Coulomb impulse theory
``slide``        a sphere sliding on the plate: deceleration vs μg, hop height
``timeconst``    the sweep of ``contact.friction_timeconst_s`` that chose the default
``knobs``        everything else that was tried at the chosen time constant
``layer``        a soft surface layer (solimp d0 < dwidth over a few µm), steel pair only
``timestep``     the time constant scaled with the step, and held fixed
``speculative``  restitution with speculative contacts and the recovery stiffness
``cost``         wall time per step of a layer of spheres on the plate
``rolling``      rolling friction: a sphere rolling on the level, the incline at which one
                 starts to roll, against MuJoCo's cone and the DEM (the study's table where
                 the configuration has no rolling friction)

Tables are Markdown (``docs/contact_calibration.md`` holds a full run). A cell
marked ``✗`` misses its target.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time

from spreader_mj.study import calibration as cal
from spreader_mj.config.params import Config, load_config
from spreader_mj.config.shipped import STUDY_DEM

RESTITUTION_TOL = 0.05
TANGENTIAL_TARGET = 0.82
TANGENTIAL_TOL = 0.05
SLIDE_TOL = 0.05
HOP_TARGET_MM = 3.0
BLADE_LOAD_MPS2 = 1000.0
"""Pressing acceleration of a particle on a blade: 2ωv_r is ~1000–2300 m/s² at 700 rpm."""

SECTIONS = ("restitution", "oblique", "slide", "timeconst", "knobs", "layer", "timestep", "speculative", "cost",
            "rolling")
ROLLING_DECELERATION_TOL = 0.02
ROLLING_ONSET_TOL_DEG = 0.05


def table(headers, rows) -> str:
    out = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in headers) + "|"]
    out += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(out)


def mark(ok: bool) -> str:
    return "" if ok else " ✗"


def contact_with(config: Config, **contact) -> Config:
    """``config`` with contact overrides; the recovery stiffness is kept valid for the step."""
    solver = contact.pop("solver", {})
    merged = dict(contact)
    dt = solver.get("timestep_s", config.solver.timestep_s)
    rec = getattr(config.contact, "recovery_timeconst_s", None)
    if rec and "recovery_timeconst_s" not in merged and rec < 5 * dt:
        merged["recovery_timeconst_s"] = 5 * dt
    return config.replace(contact=merged, solver=solver)


def describe(config: Config) -> str:
    c, s = config.contact, config.solver
    parts = [f"timestep_s={s.timestep_s:g}", f"integrator={s.integrator}", f"solver={s.solver}"]
    parts += [f"{f.name}={getattr(c, f.name)}" for f in dataclasses.fields(c)
              if f.name not in ("particle_collisions",)]
    return ", ".join(parts)


# --------------------------------------------------------------------------- sections

def section_restitution(config: Config, quick: bool) -> str:
    speeds = (2, 10, 25) if quick else (1, 2, 5, 10, 20, 25, 30)
    diameters = (1.25e-3, 3.75e-3) if quick else (1.25e-3, 3.75e-3, 7.5e-3, 25e-3)
    phases = (0.1, 0.5, 0.9)
    targets = {"steel": config.contact.steel_restitution, "particle": config.contact.particle_restitution,
               "soil": config.contact.soil_restitution}
    rows = []
    for pair, target in targets.items():
        for dm in diameters:
            cells = []
            for v in speeds:
                es = [cal.measure_normal_restitution(config, pair=pair, speed_mps=v, diameter_m=dm, phase=p).restitution
                      for p in phases]
                lo, hi = min(es), max(es)
                ok = abs(lo - target) <= RESTITUTION_TOL and abs(hi - target) <= RESTITUTION_TOL
                cells.append((f"{lo:.3f}" if hi - lo < 5e-4 else f"{lo:.2f}–{hi:.2f}") + mark(ok))
            rows.append([pair, f"{dm * 1000:g}", f"{target:g}"] + cells)
    return ("Normal restitution (gravity off; min–max over contact phase 0.1/0.5/0.9 of a step; "
            "negative = went through)\n\n"
            + table(["pair", "d (mm)", "target"] + [f"{v} m/s" for v in speeds], rows))


def section_oblique(config: Config, quick: bool) -> str:
    angles = (30, 45, 60) if quick else (15, 30, 40, 45, 50, 60, 70, 80)
    rows = []
    for a in angles:
        imp = cal.measure_oblique_impact(config, speed_mps=10, angle_deg=a)
        th = cal.oblique_theory(config, angle_deg=a)
        err = cal.rebound_error(config, angle_deg=a)
        rows.append([a, f"{imp.tangential_ratio:.3f}", f"{th['tangential_ratio']:.3f}", f"{imp.slip_ratio:.3f}",
                     f"{th['slip_ratio']:.3f}", f"{imp.restitution:.3f}", f"{err:.3f}"])
    out = ("Oblique impact on steel at 10 m/s, angle from the normal (centre's tangential velocity "
           "kept, contact point's slip kept, normal restitution; rebound error = |v_out − v_theory|/|v_in|)\n\n"
           + table(["angle (°)", "kept (centre)", "theory", "slip kept", "theory", "e", "rebound error"], rows))
    rows = []
    speeds = (2, 10, 25)
    diameters = (1.25e-3, 3.75e-3) if quick else (1.25e-3, 3.75e-3, 7.5e-3, 12.5e-3, 25e-3)
    for dm in diameters:
        cells = []
        for v in speeds:
            imp = cal.measure_oblique_impact(config, speed_mps=v, diameter_m=dm)
            ok = abs(imp.tangential_ratio - TANGENTIAL_TARGET) <= TANGENTIAL_TOL
            cells.append(f"{imp.tangential_ratio:.3f} / {imp.restitution:.3f}" + mark(ok))
        rows.append([f"{dm * 1000:g}"] + cells)
    out += ("\n\n45° impact, kept / e by speed and size (target kept 0.82 ± 0.05, "
            f"theory 1 − μ(1+e) = {cal.oblique_theory(config)['tangential_ratio']:.3f})\n\n"
            + table(["d (mm)"] + [f"{v} m/s" for v in speeds], rows))
    return out


def section_slide(config: Config, quick: bool) -> str:
    rows = []
    for v in ((5, 15) if quick else (1, 2, 5, 10, 15)):
        s = cal.measure_slide(config, speed_mps=v)
        rows.append(["g", v, f"{s.deceleration_ratio:.3f}" + mark(abs(s.deceleration_ratio - 1) <= SLIDE_TOL),
                     f"{s.first_hop_mm:.2f}", f"{s.hop_mm:.2f}" + mark(s.hop_mm <= HOP_TARGET_MM),
                     f"{s.contact_fraction:.3f}", f"{s.window_s:.3f}"])
    for v in ((2, 15) if quick else (2, 5, 15)):
        s = cal.measure_slide(config, speed_mps=v, load_mps2=BLADE_LOAD_MPS2)
        rows.append([f"{BLADE_LOAD_MPS2:g} m/s²", v,
                     f"{s.deceleration_ratio:.3f}" + mark(abs(s.deceleration_ratio - 1) <= SLIDE_TOL),
                     f"{s.first_hop_mm:.3f}", f"{s.hop_mm:.3f}", f"{s.contact_fraction:.3f}", f"{s.window_s:.4f}"])
    return ("Sliding on the steel plate, 3.75 mm sphere, no initial spin (deceleration of the centre / μ·load, "
            "over half the time to roll; hop = rise of the sphere's bottom: first flight, highest in the window)\n\n"
            + table(["load", "v (m/s)", "decel / μa", "first hop (mm)", "max hop (mm)", "contact share",
                     "window (s)"], rows))


def _row(config: Config, quick: bool, options=None, pair_overrides=None) -> list[str]:
    """The trade-off columns for one setting."""
    kw = dict(options=options, pair_overrides=pair_overrides)
    imp = cal.measure_oblique_impact(config, speed_mps=10, **kw)
    heads = [cal.measure_normal_restitution(config, speed_mps=v, **kw).restitution for v in (2, 25)]
    angles = range(15, 86, 35) if quick else range(10, 86, 5)
    err = max(cal.rebound_error(config, angle_deg=a, **kw) for a in angles)
    s5 = cal.measure_slide(config, speed_mps=5, **kw)
    s15 = cal.measure_slide(config, speed_mps=15, **kw)
    loaded = cal.measure_slide(config, speed_mps=2, load_mps2=BLADE_LOAD_MPS2, **kw)
    e_ok = all(abs(e - config.contact.steel_restitution) <= RESTITUTION_TOL for e in heads)
    return [f"{heads[0]:.3f} / {heads[1]:.3f}" + mark(e_ok),
            f"{imp.tangential_ratio:.3f}" + mark(abs(imp.tangential_ratio - TANGENTIAL_TARGET) <= TANGENTIAL_TOL),
            f"{imp.restitution:.3f}", f"{err:.3f}",
            f"{s5.deceleration_ratio:.3f}" + mark(abs(s5.deceleration_ratio - 1) <= SLIDE_TOL),
            f"{s5.first_hop_mm:.1f} / {s5.hop_mm:.1f}" + mark(s5.hop_mm <= HOP_TARGET_MM),
            f"{s15.first_hop_mm:.1f} / {s15.hop_mm:.1f}",
            f"{loaded.deceleration_ratio:.3f}" + mark(abs(loaded.deceleration_ratio - 1) <= SLIDE_TOL)]


TRADE_HEADERS = ["e 2 / 25 m/s", "45° kept", "45° e", "max rebound error", "slide 5 m/s decel",
                 "hop 5 m/s first / max (mm)", "hop 15 m/s first / max (mm)", f"decel at {BLADE_LOAD_MPS2:g} m/s², 2 m/s"]


def section_timeconst(config: Config, quick: bool) -> str:
    dt = config.solver.timestep_s
    ratios = (2, 3.5, 5) if quick else (2, 2.5, 3, 3.25, 3.5, 3.75, 4, 5, 7, 10)
    rows = []
    for k in ratios:
        c = contact_with(config, friction_timeconst_s=k * dt)
        rows.append([f"{k:g}·dt = {k * dt:.3g}"] + _row(c, quick))
    for tc in ((0.02,) if quick else (0.002, 0.02)):
        rows.append([f"{tc:g}"] + _row(contact_with(config, friction_timeconst_s=tc), quick))
    return (f"Sweep of friction_timeconst_s at dt = {dt:g} s (elliptic cone; 3.75 mm sphere; impacts at 10 m/s; "
            "max rebound error over 10–85° from the normal)\n\n"
            + table(["friction_timeconst_s"] + TRADE_HEADERS, rows))


def section_knobs(config: Config, quick: bool) -> str:
    tc = config.contact.friction_timeconst_s
    trials = [("chosen defaults", config, None, None),
              ("cone pyramidal", contact_with(config, cone="pyramidal"), None, None),
              ("impratio 10", config, {"impratio": 10.0}, None),
              ("impratio 100", config, {"impratio": 100.0}, None),
              ("noslip_iterations 3", config, {"noslip_iterations": 3}, None),
              ("noslip_iterations 3, tc 0.02", contact_with(config, friction_timeconst_s=0.02),
               {"noslip_iterations": 3}, None),
              ("condim 4", config, None, {"condim": 4}),
              ("condim 6", config, None, {"condim": 6}),
              ("impedance 0.99", contact_with(config, impedance=0.99), None, None),
              ("impedance 0.9999", contact_with(config, impedance=0.9999), None, None),
              ("solimp width 0.1 mm", contact_with(config, solimp_width_m=1e-4), None, None),
              ("solimp (0.5, 0.995, 0.1 mm)", config, None,
               {"solimp": [0.5, config.contact.impedance, 1e-4, 0.5, 2.0]}),
              ("solimp (0.9, 0.995, 1 mm)", config, None, {"solimp": [0.9, config.contact.impedance, 1e-3, 0.5, 2.0]}),
              ("speculative " + ("off" if config.contact.speculative else "on"),
               contact_with(config, speculative=not config.contact.speculative), None, None),
              *[(f"solver {name}", config.replace(solver={"solver": name}), None, None)
                for name in ("CG", "PGS", "Newton") if name != config.solver.solver],
              ("integrator Euler", config.replace(solver={"integrator": "Euler"}), None, None),
              ("pair margin 0.2 mm", config, None, {"margin": 2e-4})]
    if quick:
        trials = trials[:5]
    rows = [[label] + _row(c, quick, o, p) for label, c, o, p in trials]
    return (f"Other settings tried at friction_timeconst_s = {tc:g} s\n\n" + table(["setting"] + TRADE_HEADERS, rows))


def section_layer(config: Config, quick: bool) -> str:
    imp = config.contact.impedance
    shapes = [("model's (d0 = dwidth)", None)]
    for d0, w in ((0.1, 2e-5), (0.1, 4e-5), (0.3, 2e-5), (0.5, 2e-5)):
        shapes.append((f"({d0:g}, {imp:g}, {w * 1e6:g} µm)", {"solimp": [d0, imp, w, 0.5, 2.0]}))
    if quick:
        shapes = shapes[:2]
    phases = [(k + 0.5) / 20 for k in range(20)]
    speeds = (0.5, 1, 2, 10, 25)
    rows = []
    for label, po in shapes:
        cells = []
        for v in speeds:
            es = [cal.measure_normal_restitution(config, speed_mps=v, phase=p, pair_overrides=po).restitution
                  for p in phases]
            share = sum(abs(e - config.contact.steel_restitution) <= RESTITUTION_TOL for e in es) / len(es)
            cells.append(f"{sum(es) / len(es):.2f} / {min(es):.2f} / {share:.0%}")
        imp45 = cal.measure_oblique_impact(config, speed_mps=10, pair_overrides=po)
        s5 = cal.measure_slide(config, speed_mps=5, pair_overrides=po)
        s15 = cal.measure_slide(config, speed_mps=15, pair_overrides=po)
        rows.append([label] + cells + [f"{imp45.tangential_ratio:.3f}", f"{s5.deceleration_ratio:.3f}",
                                       f"{s5.first_hop_mm:.2f} / {s5.hop_mm:.2f}", f"{s15.first_hop_mm:.1f} / {s15.hop_mm:.1f}"])
    return ("A soft surface layer: solimp (d0, dwidth, width) of the steel pair with d0 < dwidth "
            "(not expressible with the Contact fields, which set d0 = dwidth = impedance). "
            "Restitution on steel as mean / min / share within ±0.05 over 20 contact phases\n\n"
            + table(["solimp"] + [f"e {v} m/s" for v in speeds]
                    + ["45° kept", "slide 5 m/s decel", "hop 5 m/s first / max (mm)", "hop 15 m/s first / max (mm)"],
                    rows))


def section_timestep(config: Config, quick: bool) -> str:
    dt0 = config.solver.timestep_s
    ratio = config.contact.friction_timeconst_s / dt0
    note = ""
    if getattr(config.contact, "recovery_timeconst_s", 0.0):
        # Shows the friction scaling alone; the split of fast impacts by the
        # stiffness is the speculative section's.
        config = config.replace(contact={"recovery_timeconst_s": 0.0})
        note = " (recovery stiffness off here: see the speculative section for it)"
    rows = []
    for dt in ((5e-5, 1e-4, 4e-4) if quick else (2.5e-5, 5e-5, 1e-4, 2e-4, 4e-4)):
        c = contact_with(config, friction_timeconst_s=ratio * dt, solver={"timestep_s": dt})
        rows.append([f"{dt:g}", f"{ratio:g}·dt"] + _row(c, quick))
        fixed = config.contact.friction_timeconst_s
        if dt != dt0 and fixed >= 2 * dt:
            c = contact_with(config, friction_timeconst_s=fixed, solver={"timestep_s": dt})
            rows.append([f"{dt:g}", f"{fixed:g} (fixed)"] + _row(c, quick))
    return (f"Timestep: friction_timeconst_s scaled with dt vs held fixed{note}\n\n"
            + table(["dt (s)", "friction_timeconst_s"] + TRADE_HEADERS, rows))


def section_speculative(config: Config, quick: bool) -> str:
    rec0 = getattr(config.contact, "recovery_timeconst_s", None)
    combos = [(False, 0.0), (True, 0.0)]
    if rec0 is not None:
        combos += [(False, rec0 or 1e-3), (True, rec0 or 1e-3)]
    speeds = (10, 25) if quick else (5, 10, 20, 30)
    rows = []
    for spec, rec in combos:
        kw = {"speculative": spec}
        if rec0 is not None:
            kw["recovery_timeconst_s"] = rec
        c = contact_with(config, **kw)
        for pair in ("steel", "particle"):
            for dm in (1.25e-3, 3.75e-3):
                cells = []
                for v in speeds:
                    imps = [cal.measure_normal_restitution(c, pair=pair, speed_mps=v, diameter_m=dm, phase=p)
                            for p in (0.1, 0.5, 0.9)]
                    es = [i.restitution for i in imps]
                    depth = max(i.max_penetration_m for i in imps) / (dm / 2)
                    reported = max(i.reported_depth_m for i in imps) / (dm / 2)
                    ok = all(abs(e - 0.6) <= RESTITUTION_TOL for e in es)
                    cells.append(f"{min(es):.2f}–{max(es):.2f} ({depth:.2f}r / {reported:.2f}r)" + mark(ok))
                rows.append([("on" if spec else "off"), f"{rec:g}" if rec0 is not None else "–", pair,
                             f"{dm * 1000:g}"] + cells)
    return ("Speculative contacts × recovery stiffness (restitution min–max over contact phase; "
            "deepest overlap in radii: geometric / as reported by mjContact.dist)\n\n"
            + table(["speculative", "recovery_timeconst_s", "pair", "d (mm)"] + [f"{v} m/s" for v in speeds], rows))


def section_cost(config: Config, quick: bool) -> str:
    dt = config.solver.timestep_s
    trials = [("chosen defaults", config, None),
              ("friction_timeconst_s 2·dt", contact_with(config, friction_timeconst_s=2 * dt), None),
              ("friction_timeconst_s 0.02", contact_with(config, friction_timeconst_s=0.02), None),
              ("cone pyramidal", contact_with(config, cone="pyramidal"), None),
              ("speculative " + ("off" if config.contact.speculative else "on"),
               contact_with(config, speculative=not config.contact.speculative), None),
              ("noslip_iterations 3", config, {"noslip_iterations": 3}),
              *[(f"solver {name}", config.replace(solver={"solver": name}), None)
                for name in ("CG", "PGS", "Newton") if name != config.solver.solver]]
    sizes = (200,) if quick else (200, 1000)
    # Other work on the machine makes single timings noisy: interleave the
    # settings over rounds and keep each one's best.
    best = {}
    for _ in range(2 if quick else 3):
        for label, c, o in trials:
            for n in sizes:
                r = cal.measure_step_cost(c, n_spheres=n, steps=100 if quick else 200, repeats=1, options=o)
                if (label, n) not in best or r.us_per_step < best[label, n].us_per_step:
                    best[label, n] = r
    rows = [[label] + [f"{best[label, n].us_per_step:.0f} µs ({best[label, n].contacts:.0f} contacts)" for n in sizes]
            for label, _, _ in trials]
    return (f"Cost per step, one thread: a layer of 3.75 mm spheres sliding on the plate, pressed at "
            f"{BLADE_LOAD_MPS2:g} m/s² (thread CPU time, best of interleaved rounds)\n\n"
            + table(["setting"] + [f"N = {n}" for n in sizes], rows))


def section_rolling(config: Config, quick: bool) -> str:
    c = config.contact
    if not (c.steel_rolling_friction or c.particle_rolling_friction or c.soil_rolling_friction):
        config = load_config(f"configs/{STUDY_DEM}")
        source = f"the study's DEM table (configs/{STUDY_DEM})"
    else:
        source = "the configuration given"
    trials = [(pair, config, pair) for pair in cal.PAIRS]
    # The cone's coupling where sliding friction is as small as the rolling one: steel at the default 0.11.
    coupled = config.replace(contact={"steel_friction": 0.11, "steel_rolling_friction": 0.11})
    trials += [("steel, μ = μ_r = 0.11", coupled, "steel"),
               ("steel, μ = μ_r = 0.11, pyramidal", coupled.replace(contact={"cone": "pyramidal"}), "steel")]
    diameters = (3.75e-3,) if quick else (1.25e-3, 3.75e-3, 25e-3)
    rows = []
    for label, cfg, pair in trials:
        mu, _, mu_r = cal.pair_coefficients(cfg, pair)
        th = cal.rolling_theory(cfg, pair=pair)
        for dm in diameters:
            roll = cal.measure_rolling(cfg, pair=pair, diameter_m=dm)
            ratio = roll.deceleration_mps2 / th.deceleration_mps2
            onset = cal.measure_roll_onset_deg(cfg, pair=pair, diameter_m=dm)
            rows.append([label, f"{mu:g}", f"{mu_r:g}", f"{dm * 1000:g}", f"{th.deceleration_dem_mps2:.4f}",
                         f"{th.deceleration_mps2:.4f}", f"{roll.deceleration_mps2:.4f}",
                         f"{ratio:.4f}" + mark(abs(ratio - 1) <= ROLLING_DECELERATION_TOL),
                         f"{roll.max_slip_mps:.3f}", f"{th.onset_dem_deg:.3f}", f"{th.onset_deg:.3f}",
                         f"{onset:.3f}" + mark(abs(onset - th.onset_deg) <= ROLLING_ONSET_TOL_DEG)])
    return (f"Rolling friction with {source}: a sphere set rolling at 1 m/s on the level surface (deceleration "
            f"over half its time to stop, slip = fastest contact point) and the incline at which a sphere at rest "
            f"starts to roll (bisection to 0.01°); DEM = independent rolling limit, MuJoCo = its friction cone "
            f"(calibration.rolling_theory); targets ±{ROLLING_DECELERATION_TOL:.0%} and ±{ROLLING_ONSET_TOL_DEG}° "
            f"of MuJoCo's\n\n"
            + table(["pair", "μ", "μ_r", "d (mm)", "a DEM (m/s²)", "a MuJoCo", "a measured", "measured / MuJoCo",
                     "slip (m/s)", "onset DEM (°)", "onset MuJoCo", "onset measured"], rows))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer speeds, sizes and settings (~20 s)")
    parser.add_argument("--config", help="TOML file of parameters (default: the defaults)")
    parser.add_argument("--section", action="append", choices=SECTIONS, help="run only these (repeatable)")
    args = parser.parse_args(argv)
    config = load_config(args.config)
    print(f"# Contact calibration ({'quick' if args.quick else 'full'})\n")
    print(f"Settings: {describe(config)}\n")
    for name in args.section or SECTIONS:
        t0 = time.perf_counter()
        text = globals()[f"section_{name}"](config, args.quick)
        print(f"## {name}\n\n{text}\n\n({time.perf_counter() - t0:.1f} s)\n", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
