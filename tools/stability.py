"""Stability on stiff and extreme cases: every case completes with its invariants or stops with a diagnosis.

    python tools/stability.py                 # every case (~5–10 min on 2 cores), Markdown table
    python tools/stability.py --quick         # the CI subset (short runs)
    python tools/stability.py --case rpm1500 --case dt4e-4_rpm1500
    python tools/stability.py --json out.json --md docs-table.md

Each case is a ``single`` scene run (:func:`spreader_mj.sim.simulation.simulate`)
with some parameters pushed: disc speed 300–1500 rpm, the time step up to
4e-4 s, the smallest and largest particles together (1.25 and 25 mm, mass ratio
8000), a dense feed (20 kg/s), contact time constants near the step, τ from
45° to 135°. For each it reports

* the outcome: ``completed`` or ``stopped`` by a named guard (with its message);
* the deepest penetration over the particle radius (``stats``, removed
  particles' included), and the tunnelling count (crossings, each removed);
* the removals: parcels a guard found at fault alone and removed
  (``solver.max_removed_mass_fraction``), their reasons and share of the fed mass;
* energy: the peak exit speed over ωR (a slide gives ≤ √2; impacts and
  collisions with heavier particles more; the energy guard stops at 2.5 ωR plus
  release and fall speeds), and the drift of the Jacobi integral of a single
  frictionless particle sliding out along the blade with gravity off, at the
  case's step, speed, τ, contact constants and smallest and largest size
  (:func:`energy_drift`; positive = energy made by the integration);
* the invariants: mass balance (lost mass exactly 0, removed mass booked apart), disc speed within 0.5 %
  of the set speed, every event either NaN (not happened) or finite, and every
  parcel that left the unit with a finite exit record;
* thread CPU time and wall time.

Verdict ``ok``: completed with every invariant held; ``stopped``: a guard
stopped it with a diagnosis and what was produced up to then holds the
invariants; ``FAIL`` otherwise (a silently wrong or non-finite result).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from spreader_mj.sim import events as ev  # noqa: E402
from spreader_mj.measure import metrics  # noqa: E402
from spreader_mj.config.params import Config  # noqa: E402
from spreader_mj.sim.simulation import simulate  # noqa: E402

DISC_SPEED_TOL = 0.005
ENERGY_DRIFT_TOL = 0.01
"""Largest gain of the Jacobi integral on the frictionless blade (:func:`energy_drift`), as a
fraction of the exit kinetic energy relative to the blade."""

BIG_SMALL = {"size_classes_mm": [1.25, 25.0], "mass_fractions": [0.8, 0.2]}
"""The smallest and the largest particles together: mass ratio (25 / 1.25)³ = 8000 (one parcel
in five a 25 mm sphere; the inlet patch is widened to release them without overlap)."""
WIDE_INLET = {"feed_spread_m": 0.06}


def _dt(dt: float, *, keep_round: bool = True) -> dict:
    """A time step with the friction time constant kept at 3.5 steps (docs/contact_calibration.md).

    ``keep_round``: hold the bookkeeping round at the default's duration (4 ms) by
    scaling ``guard_interval_steps``; otherwise the default 80 steps make a 32 ms round
    at 4e-4 s, and the feed guard (a parcel blocked for 52 ms) trips on a few blade passes.
    """
    solver = {"timestep_s": dt}
    if keep_round:
        d = Config().solver
        solver["guard_interval_steps"] = max(1, int(round(d.guard_interval_steps * d.timestep_s / dt)))
    return {"solver": solver, "contact": {"friction_timeconst_s": 3.5 * dt}}


def _merge(*parts: dict) -> dict:
    out: dict[str, dict] = {}
    for p in parts:
        for section, values in p.items():
            out.setdefault(section, {}).update(values)
    return out


@dataclass(frozen=True)
class Case:
    name: str
    what: str
    overrides: dict = field(default_factory=dict)
    duration_s: float = 0.3
    quick: bool = False
    """Part of the CI subset (run with ``duration_s`` cut to ``QUICK_DURATION_S``)."""


QUICK_DURATION_S = 0.12

CASES = (
    Case("defaults", "the defaults", {}, quick=True),
    Case("rpm300", "disc at 300 rpm", {"operation": {"speed_rpm": 300}}),
    Case("rpm300_wide", "300 rpm, inlet patch widened to 6 cm", {"operation": {"speed_rpm": 300}, "feed": {"feed_spread_m": 0.06}}),
    Case("rpm1500", "disc at 1500 rpm", {"operation": {"speed_rpm": 1500}}, quick=True),
    Case("nospec", "speculative contacts off (at the default step)", {"contact": {"speculative": False}}),
    Case("nospec_rpm1500", "speculative off at 1500 rpm", {"contact": {"speculative": False},
                                                           "operation": {"speed_rpm": 1500}}),
    Case("nospec_sizes8000", "speculative off, mass ratio 8000",
         {"contact": {"speculative": False}, "material": BIG_SMALL, "feed": WIDE_INLET}),
    Case("dt2e-4", "time step 2e-4 s", _dt(2e-4)),
    Case("dt4e-4", "time step 4e-4 s (the largest allowed)", _dt(4e-4), quick=True),
    Case("dt4e-4_steps", "4e-4 s with the default 80-step bookkeeping round (32 ms)", _dt(4e-4, keep_round=False)),
    Case("dt4e-4_nospec", "4e-4 s without speculative contacts", _merge(_dt(4e-4), {"contact": {"speculative": False}})),
    Case("dt4e-4_rpm1500", "4e-4 s at 1500 rpm", _merge(_dt(4e-4), {"operation": {"speed_rpm": 1500}})),
    Case("sizes8000", "1.25 and 25 mm spheres together (mass ratio 8000)", {"material": BIG_SMALL, "feed": WIDE_INLET}, quick=True),
    Case("sizes8000_dt4e-4", "mass ratio 8000 at 4e-4 s", _merge(_dt(4e-4), {"material": BIG_SMALL, "feed": WIDE_INLET})),
    Case("dense", "dense feed: 20 kg/s, 3000 parcels/s", {"feed": {"feed_rate_kgps": 20.0, "parcels_per_second": 3000}},
         duration_s=0.2),
    Case("dense_wide", "dense feed through a 6 cm inlet patch",
         {"feed": {"feed_rate_kgps": 20.0, "parcels_per_second": 3000, **WIDE_INLET}}, duration_s=0.2),
    Case("dense_sizes8000", "dense feed with mass ratio 8000",
         {"feed": {"feed_rate_kgps": 20.0, "parcels_per_second": 3000, **WIDE_INLET}, "material": BIG_SMALL},
         duration_s=0.2),
    Case("stiff_friction", "friction time constant 2 steps (the smallest allowed)",
         {"contact": {"friction_timeconst_s": None}}, quick=True),
    Case("stiff_recovery", "contact stiffness with a 5-step recovery time (the smallest allowed)",
         {"contact": {"recovery_timeconst_s": None}}),
    Case("tau45", "τ = 45°", {"geometry": {"tau_deg": 45.0}}, quick=True),
    Case("tau65", "τ = 65°", {"geometry": {"tau_deg": 65.0}}),
    Case("tau110", "τ = 110°", {"geometry": {"tau_deg": 110.0}}),
    Case("tau135", "τ = 135°", {"geometry": {"tau_deg": 135.0}}, quick=True),
    Case("worst", "1500 rpm, 4e-4 s, mass ratio 8000, dense feed, τ = 135°",
         _merge(_dt(4e-4), {"operation": {"speed_rpm": 1500}, "material": BIG_SMALL,
                            "feed": {"feed_rate_kgps": 20.0, "parcels_per_second": 3000, **WIDE_INLET},
                            "geometry": {"tau_deg": 135.0}}), duration_s=0.2),
)


def case_config(case: Case, base: Config | None = None, *, duration_s: float | None = None) -> Config:
    """The case's configuration: scene ``single`` fed through the release box (the cases widen and
    densify it, and change the sizes a landing set would fix), its overrides, the stiff constants
    at their minimum."""
    base = base or Config()
    over = _merge({"run": {"scene": "single", "duration_s": duration_s or case.duration_s},
                   "feed": {"landings_file": ""}}, case.overrides)
    dt = over.get("solver", {}).get("timestep_s", base.solver.timestep_s)
    contact = over.get("contact", {})
    if "friction_timeconst_s" in contact and contact["friction_timeconst_s"] is None:
        contact["friction_timeconst_s"] = 2.0 * dt
    if "recovery_timeconst_s" in contact and contact["recovery_timeconst_s"] is None:
        contact["recovery_timeconst_s"] = 5.0 * dt
    return base.replace(**over)


def _finite_events(e: ev.Events) -> tuple[bool, str]:
    """No ±inf anywhere; a parcel that left the unit has a finite exit record."""
    for name, arr in e.as_dict().items():
        a = np.asarray(arr)
        if np.issubdtype(a.dtype, np.floating) and np.isinf(a).any():
            return False, f"inf in {name}"
    left = np.isin(e.state, (ev.AIRBORNE, ev.LANDED)) & np.isfinite(e.first_contact_time_s)
    bad = left & ~(np.all(np.isfinite(e.exit_vel_mps), axis=1) & np.all(np.isfinite(e.exit_pos_m), axis=1))
    if bad.any():
        return False, f"{int(bad.sum())} parcels left the unit without a finite exit record"
    landed = e.state == ev.LANDED
    if np.any(~np.all(np.isfinite(e.land_pos_m[landed]), axis=1)):
        return False, "a landed parcel has no finite landing point"
    return True, ""


def exit_speed_figures(result) -> dict[str, float]:
    """Peak exit speed over ωR, and over the bound of the stepper's energy guard."""
    config = result.config
    omega_r = config.operation.omega_radps * config.geometry.disc_radius_m
    g = config.material.gravity_mps2
    bound = (2.5 * omega_r + math.sqrt(2 * g * (config.geometry.disc_height_m + 2.0)) + 5.0
             + float(np.linalg.norm(config.feed.inlet_velocity_mps)))
    v = result.events.exit_vel_mps
    ok = np.all(np.isfinite(v), axis=1)
    peak = float(np.linalg.norm(v[ok], axis=1).max()) if ok.any() else math.nan
    return {"exit_speed_peak_over_omega_r": peak / omega_r, "exit_speed_peak_over_guard": peak / bound}


def energy_drift(config: Config) -> dict[str, float]:
    """Drift of the Jacobi integral on a frictionless blade, gravity off, at the case's numerics.

    The single particle of ``spreader_mj.study.accuracy`` (point mass, blades aligned
    with the reference's plane) slides out from SPEC §5's start with μ = 0 and
    g = 0, for the smallest and the largest size of the case; in the rotating
    frame J = ½|v_rel|² − ½|Ω × p|² is then constant except for what a normal
    impact removes (the face, for τ > 90°). The drift is J(exit) − J(0) over
    ½|v_rel(exit)|²: positive is energy made by the integration.
    """
    from spreader_mj.study import accuracy
    from spreader_mj.machine import frames

    out = {}
    sizes = config.material.size_classes_mm
    for label, d_mm in (("small", min(sizes)), ("large", max(sizes))):
        d = d_mm / 1000
        mass = config.material.particle_density_kgpm3 * math.pi / 6 * d ** 3
        cfg = accuracy.particle_config(config).replace(
            contact={"steel_friction": 0.0}, material={"gravity_mps2": 0.0, "reference_particle_mass_kg": mass})
        run = accuracy.run_particle(cfg, point_mass=True, align="plane", keep_trajectory=True, t_end_s=0.1)
        traj = run.trajectory
        if not run.ok or traj is None or len(traj) < 2:
            out[f"energy_drift_{label}"] = math.nan
            out[f"energy_probe_{label}"] = run.exit_reason
            continue
        g = cfg.geometry
        omega = cfg.operation.omega_radps
        spin = frames.spin_vector(side=1, tilt_rad=math.radians(g.disc_tilt_deg), omega_radps=omega)
        centre = frames.disc_centre(side=1, spacing_m=g.disc_spacing_m)
        k = int(np.searchsorted(traj[:, 0], run.t_s)) - 1  # last sample on the blade
        p0 = traj[0, 1:4] - centre
        # the start (at rest relative to the blade): J0 = -½|Ω × p0|²
        j0 = -0.5 * float(np.cross(spin, p0) @ np.cross(spin, p0))
        p, v = traj[k, 1:4] - centre, traj[k, 4:7]
        w = np.cross(spin, p)
        v_rel = v - w
        j = 0.5 * float(v_rel @ v_rel) - 0.5 * float(w @ w)
        out[f"energy_drift_{label}"] = (j - j0) / (0.5 * float(v_rel @ v_rel))
        out[f"energy_probe_{label}"] = run.exit_reason
    return out


def run_case(case: Case, base: Config | None = None, *, duration_s: float | None = None) -> dict[str, Any]:
    """Run one case; the row of the stability table (see the module notes)."""
    config = case_config(case, base, duration_s=duration_s)
    c0, w0 = time.thread_time(), time.perf_counter()
    try:
        result = simulate(config)
    except Exception as exc:  # an exception that is not a guard is a failure of the case
        return {"case": case.name, "what": case.what, "verdict": "FAIL", "outcome": "exception",
                "guard": "", "message": f"{type(exc).__name__}: {exc}", "cpu_s": time.thread_time() - c0,
                "wall_s": time.perf_counter() - w0, "duration_s": config.run.duration_s}
    cpu, wall = time.thread_time() - c0, time.perf_counter() - w0
    e = result.events
    stopped = result.stopped
    balance = metrics.mass_balance(e.subset(np.flatnonzero(e.state != ev.PENDING)), end_time_s=result.end_time_s)
    removals = metrics.removals(e)
    finite, why = _finite_events(e)
    disc = float(result.stats["disc_speed_max_rel_error"])
    row: dict[str, Any] = {
        "case": case.name, "what": case.what, "duration_s": config.run.duration_s,
        "outcome": "stopped" if stopped else "completed", "guard": (stopped or {}).get("guard") or "",
        "stop_time_s": (stopped or {}).get("time_s"), "message": (stopped or {}).get("message", ""),
        "max_penetration_ratio": float(result.stats["max_penetration_ratio"]),
        "max_squeeze_ratio": float(result.stats["max_squeeze_ratio"]),
        "tunnelling": removals["by_reason"]["tunnelling"],
        "removed": removals["count"], "removed_fraction": removals["fraction_of_fed_mass"],
        "removed_by_reason": {k: n for k, n in removals["by_reason"].items() if n},
        "disc_speed_max_rel_error": disc, "mass_lost_kg": balance["lost"], "mass_fed_kg": balance["fed"],
        "finite": finite, "finite_note": why, "released": int(np.count_nonzero(e.state != ev.PENDING)),
        "exited": int(np.count_nonzero(np.all(np.isfinite(e.exit_vel_mps), axis=1))),
        "handoffs": int(result.stats["handoffs"]), "mujoco_steps": int(result.stats["mujoco_steps"]),
        "cpu_s": cpu, "wall_s": wall, **exit_speed_figures(result), **energy_drift(config)}
    invariants = [("mass balance", balance["lost"] == 0.0), ("finite", finite),
                  ("disc speed", disc <= DISC_SPEED_TOL),
                  ("energy", not (row["exit_speed_peak_over_guard"] > 1.0)),
                  ("energy drift", all(not (row[f"energy_drift_{k}"] > ENERGY_DRIFT_TOL) for k in ("small", "large")))]
    broken = [name for name, ok in invariants if not ok]
    row["broken"] = ", ".join(broken)
    if stopped:
        # A stop must name its guard and say why; what it produced must hold (disc speed
        # is not judged at the moment something went wrong).
        named = bool(row["guard"]) and bool(row["message"])
        held = [b for b in broken if b != "disc speed"]
        row["verdict"] = "stopped" if named and not held else "FAIL"
    else:
        row["verdict"] = "ok" if not broken else "FAIL"
    return row


def _f(x, digits=2) -> str:
    return "–" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{x:.{digits}f}"


def _drift(row: dict, label: str) -> str:
    value = row.get(f"energy_drift_{label}", math.nan)
    return _f(100 * value) if math.isfinite(value) else f"({row.get(f'energy_probe_{label}', '?')})"


def markdown(rows: list[dict]) -> str:
    head = ("| case | what | sim s | verdict | guard (t) | max pen / r | max squeeze / r | tunnel | removed (% fed) | "
            "disc speed err % | "
            "lost kg | finite | peak exit v / ωR | J drift % small / large | exited | CPU s | wall s |")
    lines = [head, "|" + "|".join("---" for _ in range(head.count("|") - 1)) + "|"]
    for r in rows:
        if r.get("outcome") == "exception":
            lines.append(f"| {r['case']} | {r['what']} | {r['duration_s']:g} | **FAIL** | {r['message'][:80]} |"
                         + " |" * 12)
            continue
        guard = f"{r['guard']} ({r['stop_time_s']:.3f} s)" if r["guard"] else ""
        verdict = r["verdict"] if r["verdict"] != "FAIL" else f"**FAIL** ({r['broken']})"
        removed = "0" if not r["removed"] else (
            f"{r['removed']} ({', '.join(f'{k} {n}' for k, n in r['removed_by_reason'].items())}; "
            f"{_f(100 * r['removed_fraction'], 3)} %)")
        lines.append(
            f"| {r['case']} | {r['what']} | {r['duration_s']:g} | {verdict} | {guard} | "
            f"{_f(r['max_penetration_ratio'])} | {_f(r['max_squeeze_ratio'])} | {r['tunnelling']} | {removed} | {_f(100 * r['disc_speed_max_rel_error'], 3)} | "
            f"{r['mass_lost_kg']:g} | {'yes' if r['finite'] else 'NO ' + r['finite_note']} | "
            f"{_f(r['exit_speed_peak_over_omega_r'])} | {_drift(r, 'small')} / {_drift(r, 'large')} | {r['exited']} | {_f(r['cpu_s'], 1)} | {_f(r['wall_s'], 1)} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help=f"the CI subset, {QUICK_DURATION_S} s each")
    p.add_argument("--case", action="append", default=[], help="only these cases (repeatable)")
    p.add_argument("--json", metavar="FILE", help="also write the rows as JSON")
    p.add_argument("--md", metavar="FILE", help="also write the Markdown table to FILE")
    args = p.parse_args(argv)
    names = {c.name for c in CASES}
    unknown = [n for n in args.case if n not in names]
    if unknown:
        p.error(f"unknown case(s) {', '.join(unknown)}; allowed: {', '.join(sorted(names))}")
    cases = [c for c in CASES if (not args.case or c.name in args.case) and (not args.quick or c.quick)]
    rows = []
    for case in cases:
        row = run_case(case, duration_s=QUICK_DURATION_S if args.quick else None)
        rows.append(row)
        print(f"{case.name}: {row['verdict']} {row.get('guard', '')} cpu {row['cpu_s']:.1f} s", file=sys.stderr,
              flush=True)
    text = markdown(rows)
    print(text)
    if args.md:
        Path(args.md).write_text(text)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1, default=float) + "\n")
    return 0 if all(r["verdict"] != "FAIL" for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
