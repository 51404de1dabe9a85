"""``summary.json`` of a run: the study's metrics from a :class:`SimulationResult`."""

from __future__ import annotations

import importlib.resources
import json
import math
from pathlib import Path

import numpy as np

from spreader_mj.measure import metrics
from spreader_mj.measure import pattern
from spreader_mj.sim.events import AIRBORNE, LANDED, ON_UNIT, PENDING, REMOVED
from spreader_mj.machine.model import scene_sides
from spreader_mj.config.files import json_clean
from spreader_mj.config.params import ParameterError, to_dict
from spreader_mj.sim.simulation import SimulationResult

NUMERICAL_ERROR_FILE = Path(__file__).resolve().parent / "numerical_error.json"
"""Where ``spreader-mj accuracy --install`` writes the table (package data of ``spreader_mj.study``)."""


def numerical_error_table() -> dict | None:
    """The installed ``numerical_error.json`` (package data, read through importlib.resources), or None."""
    resource = importlib.resources.files("spreader_mj.study").joinpath("numerical_error.json")
    if not resource.is_file():
        return None
    return json.loads(resource.read_text())
"""Written by ``spreader-mj accuracy``: measured error of each metric per solver setting."""


def _note_if_sparse(fan: dict) -> dict:
    if fan["particles"] < metrics.RELIABLE_FAN_PARTICLES:
        fan["note"] = (f"only {fan['particles']} particles in the band (fewer than "
                       f"{metrics.RELIABLE_FAN_PARTICLES}): the edges are uncertain by degrees")
    return fan


def _snapshot_fan(result: SimulationResult, side: int) -> dict | None:
    if result.snapshot_pos_m is None:
        return None
    try:
        fan = metrics.stream_fan_angles(result.events, result.snapshot_pos_m, side=side)
    except ValueError:
        return None
    spread = metrics.fan_edge_spread(result.events, result.snapshot_pos_m, side=side)
    fan["inner_edge_se_deg"], fan["outer_edge_se_deg"] = spread["inner_edge_se_deg"], spread["outer_edge_se_deg"]
    return _note_if_sparse(fan)


def _two_disc(px: dict | None, nx: dict | None, combined: dict | None, *, direct: bool) -> dict:
    """Two-disc figures: the combined fan measured directly, and the study's formulas by name."""
    out = {"overall_scattering_angle_deg": combined["overall_scattering_angle_deg"] if combined else None,
           "overall_scattering_angle_se_deg": combined["overall_scattering_angle_se_deg"] if combined else None,
           "combined_fan": combined}
    if px is None:
        return out
    mirrored = metrics.mirrored_fan_angles(px)
    out["mirrored"] = mirrored
    if direct:
        study = metrics.dual_fan_angles(px, nx) if nx is not None else None
        out["outer_px_plus_outer_nx_deg"] = study["outer_px_plus_outer_nx_deg"] if study else None
        out["overlap_separation_deg"] = study["overlap_separation_deg"] if study else None
        out["two_disc_source"] = ("direct two-disc simulation (the study's 2 x outer / 2 x inner of the "
                                  "disc_px stream under 'mirrored')")
    else:
        out["outer_px_plus_outer_nx_deg"] = mirrored["study_2x_outer_edge_deg"]
        out["overlap_separation_deg"] = mirrored["study_2x_inner_edge_deg"]
        out["two_disc_source"] = "mirroring the +x disc's stream in x = 0, as the study did"
    return out


def fan_snapshot(result: SimulationResult) -> dict:
    """The study's one-instant fan: particle-based angles at the snapshot (``metrics.fan_angles``).

    Every figure rests on the parcels in the near-outlet band (``particles``);
    each edge comes with its bootstrap standard error (``inner_edge_se_deg``,
    ``outer_edge_se_deg``, ``metrics.fan_edge_spread``); with fewer than
    ``metrics.RELIABLE_FAN_PARTICLES`` a ``note`` says so, with fewer than
    ``metrics.MIN_FAN_PARTICLES`` the angles are null. Two-disc figures are
    the study's formulas (``metrics.dual_fan_angles``, ``mirrored_fan_angles``).
    """
    sides = scene_sides(result.config.run.scene)
    px = _snapshot_fan(result, 1)
    out: dict = {"snapshot_time_s": result.snapshot_time_s}
    if px is None:
        out.update(inner_edge_deg=None, outer_edge_deg=None, scattering_angle_deg=None, particles=0,
                   note=("no snapshot: the run ended before it" if result.snapshot_pos_m is None else
                         f"fewer than {metrics.MIN_FAN_PARTICLES} airborne particles in the band "
                         f"{metrics.FAN_BAND_M[0]:g}-{metrics.FAN_BAND_M[1]:g} m from the outlet"))
        return out
    out.update(px)
    out["mirrored"] = metrics.mirrored_fan_angles(px)
    if len(sides) == 2:
        nx = _snapshot_fan(result, -1)
        out["nx"] = nx
        if nx is not None:
            out.update({k: v for k, v in metrics.dual_fan_angles(px, nx).items() if k != "particles"})
    return out


def exposure_sightings(result: SimulationResult, window_s) -> tuple:
    """(parcel (K,), pos_m (K, 3)) of every sighting of the window's parcels over the exposure's instants."""
    rows = metrics.in_window(result.events.feed_time_s, window_s)
    return metrics.exposure_samples(result.exposure, rows)


def fan_particles(result: SimulationResult, window_s) -> dict:
    """The long-exposure fan (``metrics.long_exposure_fan``) of the parcels fed in ``window_s``.

    Per disc: edges, scattering angle, each with its block-bootstrap SE; for
    two discs ``nx`` holds the second disc's; the two-disc figures are the
    combined fan measured directly (``overall_scattering_angle_deg``,
    ``metrics.combined_fan``) and the study's formulas under their own names.
    Angles are null (with a ``note``) where fewer than
    ``metrics.MIN_FAN_PARTICLES`` parcels cross the band.
    """
    e = result.events
    sides = scene_sides(result.config.run.scene)
    parcel, pos = exposure_sightings(result, window_s)
    rows = metrics.in_window(e.feed_time_s, window_s)
    fans, apexes = {}, {}
    for side in sides:
        try:
            apexes[side] = metrics.outlet_point(e.exit_pos_m[rows], e.disc[rows], side=side)
            mine = e.disc[parcel] == side
            fans[side] = _note_if_sparse(metrics.long_exposure_fan(parcel[mine], pos[mine], e.feed_time_s,
                                                                   side=side, apex=apexes[side]))
        except ValueError as exc:
            fans[side] = None
            apexes.pop(side, None)
            reason = str(exc)
    out: dict = {"window_s": list(window_s), "instants": len(result.exposure),
                 "exposure_rate_hz": result.config.measure.exposure_rate_hz}
    px = fans.get(1)
    if px is None:
        out.update(inner_edge_deg=None, outer_edge_deg=None, scattering_angle_deg=None, particles=0,
                   overall_scattering_angle_deg=None, note=f"no fan: {reason}")
        return out
    out.update(px)
    combined = None
    if len(apexes) == len(sides):
        apex = metrics.common_apex(apexes)
        if len(sides) == 1:  # the study's mirror image: the stream and its reflection in x = 0
            mine = e.disc[parcel] == 1
            parcel, pos = np.concatenate([parcel[mine]] * 2), np.concatenate([pos[mine], pos[mine] * (-1, 1, 1)])
        try:
            combined = metrics.combined_fan(parcel, pos, e.feed_time_s, apex=apex)
        except ValueError:
            combined = None
    if len(sides) == 2:
        out["nx"] = fans.get(-1)
    out.update(_two_disc(px, fans.get(-1), combined, direct=len(sides) == 2))
    return out


def contact_fingerprint(config) -> dict:
    """The contact parameters the accuracy study holds fixed (those it varies make the key).

    A run whose fingerprint differs from the study's was not part of it.
    """
    varied = {"cone", "speculative", "friction_timeconst_s"}
    return {k: v for k, v in to_dict(config)["contact"].items() if k not in varied}


FRICTION_TIMECONST_STEPS = 3.5
"""``contact.friction_timeconst_s`` follows the step at this ratio (docs/contact_calibration.md)."""


def numerical_error_key(*, timestep_s: float, integrator: str, cone: str, solver: str, speculative: bool,
                        friction_steps: float) -> str:
    """Key of ``numerical_error.json``'s entry for these solver settings.

    ``dt=…,integrator=…,cone=…,solver=…,speculative=…``, with
    ``,friction_timeconst_steps=…`` appended when the friction time constant
    is not :data:`FRICTION_TIMECONST_STEPS` steps (an entry holds for its
    ratio only). Written by ``spreader-mj accuracy``, read by every summary.
    """
    key = f"dt={timestep_s:g},integrator={integrator},cone={cone},solver={solver},speculative={speculative}"
    if not math.isclose(friction_steps, FRICTION_TIMECONST_STEPS, rel_tol=1e-6):
        key += f",friction_timeconst_steps={round(friction_steps, 6):g}"
    return key


def numerical_error(config) -> dict | None:
    """Measured numerical error of each metric at this run's solver settings, if studied."""
    table = numerical_error_table()
    if table is None:
        return None
    s, c = config.solver, config.contact
    key = numerical_error_key(timestep_s=s.timestep_s, integrator=s.integrator, cone=c.cone, solver=s.solver,
                              speculative=c.speculative, friction_steps=c.friction_timeconst_s / s.timestep_s)
    if table.get("contact") != contact_fingerprint(config):
        return {"note": "the contact model differs from the one the accuracy study measured "
                        "(rerun `spreader-mj accuracy --install`)", "study": table.get("source")}
    entry = table.get("settings", {}).get(key)
    if entry is None:
        return {"note": f"settings {key} were not part of the accuracy study", "study": table.get("source")}
    return entry


def on_unit_at_end(result: SimulationResult) -> dict:
    """Parcels released but not thrown when the run ended (on or about the unit): they are in no
    stream metric; a steady window that ends early enough holds none of them."""
    e = result.events
    on_unit = e.state == ON_UNIT
    window = metrics.steady_window_s(result.config)
    return {"parcels": int(on_unit.sum()), "mass_kg": float(e.mass_kg[on_unit].sum()),
            "in_steady_window": int((on_unit & metrics.in_window(e.feed_time_s, window)).sum())}


def missed_unit(result: SimulationResult) -> dict:
    """Parcels fed in the steady window that fell past the unit without touching it: thrown by
    nothing, so in no stream metric (a landing-set feed's stream falls nearly along the steep face,
    and part of it passes the rim before it comes down to the blades)."""
    e = result.events
    window = metrics.steady_window_s(result.config)
    fed = (e.state != PENDING) & metrics.in_window(e.feed_time_s, window)
    missed = fed & np.isnan(e.first_contact_time_s) & np.isin(e.state, (AIRBORNE, LANDED))
    fed_kg, missed_kg = float(e.mass_kg[fed].sum()), float(e.mass_kg[missed].sum())
    return {"parcels": int(missed.sum()), "mass_kg": missed_kg,
            "fraction_of_fed_mass": missed_kg / fed_kg if fed_kg > 0 else None,
            "definition": ("Parcels fed in the steady window that left the scene without touching the unit "
                           "(fell past the discs, or were struck away by other parcels before reaching them); "
                           "fraction of the mass fed in the window. Not thrown: in no stream metric.")}


def spread_pattern(result: SimulationResult) -> dict:
    """summary.json's ``spread_pattern``: the headline of :func:`spreader_mj.measure.pattern.spread_pattern`.

    A run without a pattern (too short for the window, nothing landed) gets a ``note`` saying why.
    """
    window = metrics.steady_window_s(result.config)
    try:
        sp = pattern.spread_pattern(result.events, window_s=window, config=result.config)
    except ParameterError as exc:
        return {"steady_window_s": {"start": window[0], "end": window[1]}, "note": f"no spread pattern: {exc}"}
    head = sp.headline()
    if sp.not_landed_kg > 0:
        head["note"] = (f"{sp.not_landed_kg:.3f} kg of the {sp.fed_kg:.3f} kg fed in the window had not landed "
                        f"when the run ended; the pattern is of the landed parcels")
    return head


def build_summary(result: SimulationResult, *, wall_time_s: float) -> dict:
    """Every figure of a run with its definition; NaN becomes null.

    Stream metrics count the thrown parcels fed in the steady window
    (``metrics.steady_window_s``); every thrown parcel has been flown to the ground.
    """
    e = result.events
    released = e.state != PENDING
    window = metrics.steady_window_s(result.config)
    # Thrown: left the unit after touching it (a parcel that only falls past is not thrown), and
    # not removed by a guard afterwards (those are counted under 'removals', never landed).
    thrown = (np.all(np.isfinite(e.exit_vel_mps), axis=1) & np.isfinite(e.first_contact_time_s)
              & (e.state != REMOVED))
    steady = thrown & metrics.in_window(e.feed_time_s, window)
    try:
        throw = metrics.throw_distance(e.land_pos_m[steady, 1], e.mass_kg[steady], feed_time_s=e.feed_time_s[steady])
        throw["unconverged_parcels"] = int((steady & ~np.isfinite(e.land_time_s)).sum()
                                           + on_unit_at_end(result)["in_steady_window"])
    except ValueError:
        throw = {"p50": None, "p90": None, "p95": None, "parcels": 0}
    try:
        speed = metrics.exit_speed_stats(e.exit_vel_mps[steady], feed_time_s=e.feed_time_s[steady])
        elevation = metrics.exit_elevation_stats(e.exit_vel_mps[steady], feed_time_s=e.feed_time_s[steady])
    except ValueError:
        speed = elevation = {"mean": None, "p5": None, "p95": None, "parcels": 0}
    balance = metrics.mass_balance(e.subset(np.flatnonzero(released)), end_time_s=result.end_time_s)
    summary = {
        "scene": result.config.run.scene,
        "tau_deg": result.config.geometry.tau_deg,
        "speed_rpm": result.config.operation.speed_rpm,
        "seed": result.config.run.seed,
        "steady_window_s": {"start": window[0], "end": window[1],
                            "definition": metrics.DEFINITIONS["steady_window"]},
        "throw_distance_m": throw,
        "exit_speed_mps": speed,
        "exit_elevation_deg": elevation,
        "fan_particles": fan_particles(result, window),
        "fan_snapshot": fan_snapshot(result),
        "mass_balance_kg": {k: balance[k] for k in ("fed", "landed_by_end", "airborne_at_end_flown_on",
                                                    "airborne", "on_unit", "removed", "lost")},
        "removals": metrics.removals(e),
        "on_unit_at_end": on_unit_at_end(result),
        "missed_unit": missed_unit(result),
        "particles_simulated": int(released.sum()),
        "parcel_mass_kg": float(e.mass_kg[0]) if len(e) else None,
        "real_particles_represented": float(np.nansum(e.count[released])),
        "wall_time_s": wall_time_s,
        "sim_time_s": result.config.run.duration_s,
        "timings_s": result.timings_s,
        "solver_checks": result.stats,
        "stopped": result.stopped,
        "numerical_error": numerical_error(result.config),
        "spread_pattern": spread_pattern(result),
        "definitions": dict(metrics.DEFINITIONS, **pattern.DEFINITIONS, particles_simulated=(
            "Number of parcels released; every figure rests on the parcels named in its own 'parcels' "
            "or 'particles' field. Each parcel stands for parcel_mass_kg of real material."),
            mass_balance_fed_kg="Mass of the parcels released up to the end of the run.",
            throw_distance_unconverged_parcels=(
                "Parcels of the steady window the throwing distance cannot count: thrown but not landed, or "
                "still on the unit at the end. Zero: the distance is converged (every parcel of the window "
                "thrown and landed); sweeps call it the effective throwing distance only then."),
            on_unit_at_end=("Parcels released but still on or about the unit when the simulated time ended "
                            "(not thrown: in no stream metric); in_steady_window counts those fed in the window."),
            exit_speed_population=("Exit speeds are over thrown parcels fed in the steady window: those that "
                                   "left the rim's sphere after touching the unit at a bookkeeping round, less any a guard "
                                   "removed later ('removals').")),
    }
    return json_clean(summary)
