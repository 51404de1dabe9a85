"""``summary.json`` of a run: the study's metrics from a :class:`SimulationResult`."""

from __future__ import annotations

import importlib.resources
import json
import math
from pathlib import Path

import numpy as np

from spreader_mj.measure import metrics
from spreader_mj.measure import pattern
from spreader_mj.sim.events import PENDING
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


def _fan(result: SimulationResult, side: int) -> dict | None:
    if result.snapshot_pos_m is None:
        return None
    try:
        fan = metrics.stream_fan_angles(result.events, result.snapshot_pos_m, side=side)
    except ValueError:
        return None
    spread = metrics.fan_edge_spread(result.events, result.snapshot_pos_m, side=side)
    fan["inner_edge_se_deg"], fan["outer_edge_se_deg"] = spread["inner_edge_se_deg"], spread["outer_edge_se_deg"]
    if fan["particles"] < metrics.RELIABLE_FAN_PARTICLES:
        fan["note"] = (f"only {fan['particles']} particles in the band (fewer than "
                       f"{metrics.RELIABLE_FAN_PARTICLES}): the edges are uncertain by degrees")
    return fan


def fan_particles(result: SimulationResult) -> dict:
    """Particle-based fan angles at the snapshot (``metrics.fan_angles``); two-disc angles direct and mirrored.

    Every figure rests on the parcels in the near-outlet band (``particles``);
    each edge comes with its bootstrap standard error (``inner_edge_se_deg``,
    ``outer_edge_se_deg``, ``metrics.fan_edge_spread``); with fewer than
    ``metrics.RELIABLE_FAN_PARTICLES`` a ``note`` says so, with fewer than
    ``metrics.MIN_FAN_PARTICLES`` the angles are null.
    """
    sides = scene_sides(result.config.run.scene)
    px = _fan(result, 1)
    out: dict = {"snapshot_time_s": result.snapshot_time_s}
    if px is None:
        out.update(inner_edge_deg=None, outer_edge_deg=None, scattering_angle_deg=None, particles=0,
                   overall_scattering_angle_deg=None, overlap_separation_deg=None,
                   note=("no snapshot: the run ended before it" if result.snapshot_pos_m is None else
                         f"fewer than {metrics.MIN_FAN_PARTICLES} airborne particles in the band "
                         f"{metrics.FAN_BAND_M[0]:g}-{metrics.FAN_BAND_M[1]:g} m from the outlet"))
        return out
    out.update(px)
    mirrored = metrics.mirrored_fan_angles(px)
    out["mirrored"] = mirrored
    if len(sides) == 2:
        nx = _fan(result, -1)
        out["nx"] = nx
        direct = metrics.dual_fan_angles(px, nx) if nx is not None else None
        out["overall_scattering_angle_deg"] = direct["overall_scattering_angle_deg"] if direct else None
        out["overlap_separation_deg"] = direct["overlap_separation_deg"] if direct else None
        out["two_disc_source"] = "direct two-disc simulation (mirrored one-disc values under 'mirrored')"
    else:
        out["overall_scattering_angle_deg"] = mirrored["overall_scattering_angle_deg"]
        out["overlap_separation_deg"] = mirrored["overlap_separation_deg"]
        out["two_disc_source"] = "mirroring the +x disc's stream in x = 0, as the study did"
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


STAND_IN_MARGIN_S = 0.2
"""Margin of :func:`steady_window_from_config` after spreading starts and before the run ends."""


def steady_window_from_config(result: SimulationResult) -> tuple[float, float]:
    """Stand-in for summary.json's ``steady_window_s`` (not made on this branch): feed times
    from ``STAND_IN_MARGIN_S`` after spreading starts to ``STAND_IN_MARGIN_S`` before the run ends."""
    return (result.feeder.spreading_start_s + STAND_IN_MARGIN_S,
            result.config.run.duration_s - STAND_IN_MARGIN_S)


def spread_pattern(result: SimulationResult) -> dict:
    """summary.json's ``spread_pattern``: the headline of :func:`spreader_mj.measure.pattern.spread_pattern`.

    A run without a pattern (too short for the window, nothing landed) gets a ``note`` saying why.
    """
    window = steady_window_from_config(result)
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
    """Every figure of a run with its definition; NaN becomes null."""
    e = result.events
    released = e.state != PENDING
    landed = np.isfinite(e.land_time_s)
    # Thrown: left the unit after touching it (a parcel that only falls past is not thrown).
    exited = np.all(np.isfinite(e.exit_vel_mps), axis=1) & np.isfinite(e.first_contact_time_s)
    try:
        throw = metrics.throw_distance(e.land_pos_m[landed, 1], e.mass_kg[landed])
    except ValueError:
        throw = {"p50": None, "p90": None, "p95": None, "parcels": 0}
    try:
        speed = metrics.exit_speed_stats(e.exit_vel_mps[exited])
    except ValueError:
        speed = {"mean": None, "p5": None, "p95": None, "parcels": 0}
    balance = metrics.mass_balance(e.subset(np.flatnonzero(released)))
    summary = {
        "scene": result.config.run.scene,
        "tau_deg": result.config.geometry.tau_deg,
        "speed_rpm": result.config.operation.speed_rpm,
        "seed": result.config.run.seed,
        "throw_distance_m": throw,
        "exit_speed_mps": speed,
        "fan_particles": fan_particles(result),
        "mass_balance_kg": {k: balance[k] for k in ("fed", "landed", "airborne", "on_unit", "removed", "lost")},
        "removals": metrics.removals(e),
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
            exit_speed_population=("Exit speeds are over thrown parcels: those that left the rim's sphere "
                                   "after touching the unit at a bookkeeping round.")),
    }
    return json_clean(summary)
