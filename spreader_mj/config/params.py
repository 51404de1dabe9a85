"""Typed, immutable parameters of a spreader simulation.

Every value of ``../shared/SPEC.md`` is a field here with the SPEC's value as
its default; every SPEC *assumption* is a named field too, so a study can vary
it. Units are in the field names. Validation happens once, in
:func:`validate`, called by :func:`load_config` and by the command line; the
rest of the package trusts a :class:`Config` it is handed.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from spreader_mj.config.landings import read_landings


class ParameterError(ValueError):
    """A parameter value outside its allowed range (the CLI exits with 2)."""


@dataclass(frozen=True)
class Geometry:
    """The throwing unit (SPEC §3). Lengths in metres, angles in degrees."""

    disc_radius_m: float = 0.25
    disc_tilt_deg: float = 75.0
    """Tilt α of each disc from the horizontal."""
    tau_deg: float = 80.0
    """Blade–disc angle τ: 90° stands the blade perpendicular to the disc."""
    disc_spacing_m: float = 0.32
    """Distance Lp between the two disc centres along x."""
    blades_per_disc: int = 4
    blade_root_radius_m: float = 0.04
    """Assumption: the blades span from this radius to the rim."""
    blade_height_m: float = 0.06
    """Assumption: blade height h_b off the disc face, along the blade plane."""
    blade_thickness_m: float = 0.004
    """Assumption."""
    disc_thickness_m: float = 0.005
    """Assumption."""
    disc_height_m: float = 1.0
    """Assumption: height H of the disc centres above the ground (z = -H)."""
    housing: bool = False
    """Assumption: the ejection-chamber housing is off unless a scene needs it."""


@dataclass(frozen=True)
class Operation:
    """How the machine is run."""

    speed_rpm: float = 700.0
    travel_speed_mps: float = 3.6
    """Machine travel speed; +x is rear, so the machine moves toward -x."""
    spin_kp: float = 200.0
    """Velocity-servo gain of each disc's spin actuator (N·m·s/rad)."""


@dataclass(frozen=True)
class Material:
    """Particles and their surroundings (SPEC §3 and the DEM table)."""

    particle_density_kgpm3: float = 800.0
    reference_particle_mass_kg: float = 4e-4
    """Mass of the single-particle model's particle."""
    size_classes_mm: tuple[float, ...] = (1.25, 3.75, 7.5, 12.5, 25.0)
    """Simulated sphere diameters of the sieve classes."""
    mass_fractions: tuple[float, ...] = (0.4160, 0.2615, 0.1515, 0.1440, 0.0270)
    """Mass fraction of each size class (normalised on use)."""
    steel_density_kgpm3: float = 7900.0
    gravity_mps2: float = 9.81
    air_density_kgpm3: float = 1.2


@dataclass(frozen=True)
class Contact:
    """Contact model per pair (friction μ, normal restitution e).

    MuJoCo has no JKR cohesion; the study's surface energies are not modelled.
    The solver settings are the calibrated defaults (``tools/calibrate_contact.py``).
    """

    steel_friction: float = 0.11
    steel_restitution: float = 0.6
    particle_friction: float = 0.65
    particle_restitution: float = 0.6
    soil_friction: float = 0.66
    soil_restitution: float = 0.4
    particle_collisions: bool = True
    """Particle–particle contacts; they shape the stream, so on by default."""
    friction_timeconst_s: float = 1.75e-4
    """Time constant of the friction constraint (``solreffriction``), 3.5 steps
    of the default timestep (calibrated at 1e-4 s, 3.5e-4 s): impacts then take the Coulomb tangential
    impulse (45° on steel keeps 0.824 of the tangential speed) at the price of
    hops of a lightly loaded sliding particle (first hop ~5 mm at 5 m/s). It
    does not scale with the step: keep it at ~3.5·``solver.timestep_s``
    (``docs/contact_calibration.md``)."""
    recovery_timeconst_s: float = 0.0
    """Time over which a weak contact stiffness would push an overlap out; 0 (off) by default:
    with speculative contacts any stiffness splits a fast impact over two steps and its
    restitution falls anywhere in 0…0.6 (measured, docs/contact_calibration.md)."""
    steel_layer_impedance: float = 0.1
    """solimp d0 of particle–steel contacts: with a thin soft layer (impedance rising from
    this value to ``impedance`` over ``steel_layer_width_m``) a particle sliding on a blade
    stops hopping (0.05 mm at 5 m/s instead of 4.7 mm) while impacts keep their Coulomb
    impulse (45°: 0.825); slow (< 2 m/s) impacts on steel lose some restitution. Set it
    equal to ``impedance`` to remove the layer."""
    steel_layer_width_m: float = 1e-5
    solimp_width_m: float = 0.001
    impedance: float = 0.995
    """solimp d0 = dwidth of the steel (beyond its soft layer) and soil contacts: close to 1
    makes the one-step damper nearly rigid."""
    particle_impedance: float = 0.995
    """solimp d0 = dwidth of particle–particle contacts. Their constraint leaks (1 - d) of
    the load times the mass ratio (8000 between 25 and 1.25 mm spheres), so a small sphere
    pressed by a large one is squeezed in: 2.7 radii measured once at 900 rpm (a 1.25 mm
    sphere into a 12.5 mm one; the squeeze guard stops such a run). Nearer 1 the leak
    shrinks (1.5 radii at 0.998 in that run) but the stiffer constraint makes energy in
    crowds of mixed sizes: at 0.998 the fastest exits of the mass-ratio-8000 stability
    cases reach 3.0–3.2 ωR (1.6–2.7 at 0.995), at 0.999 a default dual run threw a
    particle at 62 m/s (energy guard), and on the steel pairs 0.9999 threw them at
    85–140 m/s. Restitution is 0.600 at 2/10/25 m/s at 0.995 and at 0.998."""
    cone: str = "elliptic"
    """Friction cone: "elliptic" (honours the friction time constant) or "pyramidal"."""
    speculative: bool = True
    """MuJoCo 4 speculative contacts. On by default: without them 1.25 mm spheres
    meeting at ~20 m/s overlap by more than their radius within one 1e-4 s step."""


@dataclass(frozen=True)
class Solver:
    """MuJoCo integration settings."""

    timestep_s: float = 5e-5
    """At 1e-4 s a 1.25 mm sphere met by a blade at ~11 m/s sank 1.6 radii into it (measured,
    speculative contacts on); at 5e-5 s the deepest overlap of a default run was 0.31 radii,
    for 1.5x the cost. See docs/accuracy.md for the error against run time."""
    integrator: str = "implicitfast"
    solver: str = "Newton"
    """Newton: on a loaded unit (~50 spheres) it cost less than CG and PGS per simulated
    second (measured); avoid it at thousands of spheres with elliptic cones (notes)."""
    iterations: int = 50
    max_penetration_ratio: float = 3.0
    """Guard: stop when a particle sinks deeper than this fraction of its radius into steel
    or the ground (true overlap from the geometry, looked at every 0.1 ms). A sphere met
    head-on by a blade sinks about v·dt·(1 - steel_layer_impedance) through the soft layer
    in its first step before the damper holds it: 1.7–2.2 radii for 1.25 mm spheres at
    900 rpm and the default step (measured 1.84 in the study preset's sweep), 0.7–0.9 at
    700 rpm. At 3 radii the smallest sphere's centre is still 1.2 radii off a 4 mm blade's
    mid-plane; a centre that crosses it is the tunnelling guard's."""
    max_squeeze_ratio: float = 2.0
    """Guard: stop when two particles overlap by more than this fraction of the smaller one's
    radius; at 2 the smaller sphere is wholly inside the larger. The one-step damper has no
    positional recovery and its constraint leaks (1 - ``contact.particle_impedance``) of the
    load times the mass ratio: at impedance 0.995 a 1.25 mm sphere was squeezed 2.7 radii
    into a 12.5 mm one at 900 rpm (one run of the study preset's 54); elsewhere the deepest
    measured were 0.2–1.3 radii (stability cases, default 2 s dual runs)."""
    guard_interval_steps: int = 80
    """Steps between bookkeeping rounds (feed, events, hand-off, drag, the guards of lasting
    states: non_finite, energy): 4 ms at the default step. The tunnelling and penetration
    guards look every 0.1 ms whatever this is. Measured against 40 steps (same seeds, 2 s
    single runs): mean exit speed within 0.14 m/s (1.4 standard errors), fan edges within
    the seed-to-seed spread, 6 % less wall time."""


@dataclass(frozen=True)
class Feed:
    """How particles reach the throwing unit."""

    feed_rate_kgps: float = 6.0
    """Mass feed rate of both discs together."""
    parcels_per_second: float = 1000.0
    """Simulated parcels per second per disc; each carries the mass it stands for."""
    feed_phi_deg: float = 95.0
    """Assumption: angle φ_f on the face where the feed lands (0° top, 90° far side)."""
    feed_radius_m: float = 0.08
    """Assumption: radius r_f on the face where the feed lands."""
    feed_spread_m: float = 0.03
    """Half-width of the square inlet patch around the feed point."""
    inlet_gap_m: float = 0.03
    """Gap between a released sphere and the face (along x′)."""
    inlet_speed_mps: float = 2.5
    """Speed of released parcels toward the face (≈ a fall of 0.3 m from the hopper)."""
    pulsed: bool = False
    """Release in step with the blades instead of continuously."""
    landings_file: str = ""
    """A measured landing set (``feed_landings.npz`` of a ``full`` run, :mod:`spreader_mj.config.landings`)
    the inlets draw from instead of the square patch: each parcel's size, release position and
    velocity are one measured arrival state of its disc, in that disc's axes, so a set measured
    on one disc feeds the other mirrored. Empty: the patch (feed_phi_deg, feed_radius_m,
    feed_spread_m, inlet_gap_m, inlet_speed_mps). A relative path in a TOML file is relative to
    that file's directory."""
    landings_timing: str = "steady"
    """With landings_file: "steady" releases at parcels_per_second (continuous or pulsed) states
    resampled (mass-weighted, with replacement) from the set's steady window; "measured" replays
    every state of the set at its measured time after the full run's spreading start (its flow's
    delay, rise and fall included; parcels_per_second must then give the set's parcel mass)."""
    pool_size: int = 0
    """Particle bodies pre-allocated per disc; 0 sizes the pool from the feed."""


@dataclass(frozen=True)
class Flight:
    """Flight through the air after the throwing unit."""

    drag: bool = True
    drag_coefficient: float = 0.44
    magnus: bool = False
    handoff: bool = True
    """Carry particles that can no longer touch the unit outside MuJoCo."""
    handoff_clearance_m: float = 0.05
    """Distance outside the unit's reach at which a particle is handed off."""


@dataclass(frozen=True)
class Hopper:
    """Assumption: hopper over the gap between the discs (scene ``full``).

    The study gives no hopper dimension: every one is an assumption, drawn in
    ``docs/full_machine.md``. The pile is simulated by :mod:`spreader_mj.sim.hopper`.
    """

    width_m: float = 0.30
    """Inside length along x."""
    depth_m: float = 0.25
    """Inside length along y."""
    height_m: float = 0.40
    outlet_height_m: float = 0.35
    """Height of the hopper's floor (its top face) above the disc centres."""
    outlet_width_m: float = 0.12
    """Width (along x) of each outlet slot in the floor; a slot runs the hopper's depth."""
    outlet_offset_m: float = 0.09
    """Distance of each of two outlet slots' centre lines from the central plane x = 0,
    one slot over each disc's bladed face; 0 makes one central slot over the gap (most of
    whose material falls between the discs' lower edges)."""
    wall_thickness_m: float = 0.005
    baffle_open_time_s: float = 2.0
    """When the baffle starts to open: the spreading starts (study: 2 s)."""
    baffle_opening_m: float = 0.10
    """How far the baffle slides along +y: it uncovers the slots from their far (-y) end
    over this length (at most depth_m); it sets the outlet's flow."""
    baffle_open_duration_s: float = 0.05
    """Time the baffle takes to slide open (at constant speed)."""
    fill_time_s: float = 2.0
    """Parcels are generated in the hopper from t = 0 until this time at feed.feed_rate_kgps
    (study: 0-2 s at 6 kg/s); generation goes on after the baffle opens if this is later."""
    parcel_diameter_m: float = 0.02
    """Requested diameter of the coarse parcels the pile is made of; rounded so that one
    carries a whole number k >= 1 of the unit's parcels (k · parcel mass = its sphere's mass)."""
    timestep_s: float = 5e-4
    """Step of the hopper's own MuJoCo model (the pile needs no blade-sized step)."""
    contact_timeconst_s: float = 2e-3
    """Time constant of the pile's soft contacts (solref, critically damped); >= 2 timestep_s."""
    solver_tolerance: float = 1e-4
    """Constraint solver tolerance of the hopper model (CG); 1e-8 costs ~2x for the same pile."""
    sleep_tolerance_mps: float = 0.01
    """Speed below which a settled island of the pile may sleep (MuJoCo sleeping)."""
    conveyor_speed_mps: float = 0.0
    """v_cs of a moving floor: the floor plates drag the bottom layer toward the slots at this
    speed (belt friction, steel μ); 0: no conveyor, the outlet alone meters the flow."""


@dataclass(frozen=True)
class Camera:
    """The study's view: on the throw side, looking along -y.

    The default is orthographic (the x-z cross-section, undistorted) and frames
    the fan's near-outlet band (``metrics.FAN_BAND_M``, 0.5-2 m from the outlet)
    with the outlet 0.3 m above the frame's bottom; a perspective photograph
    is ``orthographic = false`` with its own ``distance_m`` and ``fovy_deg``
    (for example 4 m and 40 deg: the stream then passes the camera).
    """

    distance_m: float = 50.0
    """Distance along +y from the discs; 50 m stands beyond every parcel of a 1-2 s run."""
    height_m: float = 1.25
    """Height of the camera above the disc centres (orthographic: the view's centre)."""
    fovy_deg: float = 40.0
    """Vertical field of view of a perspective camera."""
    orthographic: bool = True
    view_height_m: float = 2.6
    """Height of an orthographic view in metres (fovy_deg is then unused)."""
    lateral_m: float = 0.0
    """World x of the camera (0: on the central plane between the discs)."""
    min_dot_px: float = 3.0
    """Smallest drawn particle diameter in pixels (real particles are often sub-pixel); 3 px dots
    give the image's fan within 1 deg of the particles' (2 px: 1.4 deg, the pixels per dot vary more)."""
    equal_dots: bool = True
    """Draw every parcel min_dot_px across whatever its size: parcels carry equal mass, so the
    image's brightness follows mass density (true sizes would weight the few 25 mm parcels
    ~20x by area); False: true diameter, at least min_dot_px."""
    width_px: int = 1280
    height_px: int = 960
    snapshot_after_s: float = 1.0
    """Snapshot time after spreading starts."""


@dataclass(frozen=True)
class Pattern:
    """The spread pattern on the field (:mod:`spreader_mj.measure.pattern`, ``docs/pattern.md``).

    Defaults: the test-hall layout of ISO 5690-1 / EN 13739-2, a continuous row of 0.5 m × 0.5 m
    collecting trays across the track, and the usual CV limits of 15 % and 25 %.
    """

    tray_width_m: float = 0.5
    """Width of a collecting tray across the track."""
    tray_spacing_m: float = 0.5
    """Centre-to-centre distance of neighbouring trays; equal to tray_width_m: a continuous row."""
    tray_length_m: float = 0.5
    """Length of a tray along the travel direction (scales the tray masses only)."""
    bin_m: float = 0.25
    """Strip width of the transverse distribution written to transverse.csv."""
    map_cell_m: float = 0.5
    """Cell size of the deposit map."""
    width_min_m: float = 4.0
    width_max_m: float = 30.0
    width_step_m: float = 0.5
    """Working widths W examined: width_min_m to width_max_m (inclusive) in these steps."""
    cv_limits_pct: tuple[float, ...] = (15.0, 25.0)
    """CV limits: the working width is the largest W whose CV is at most each."""


@dataclass(frozen=True)
class Run:
    """What one run simulates."""

    scene: str = "single"
    duration_s: float = 2.0
    seed: int = 1


@dataclass(frozen=True)
class Config:
    """All parameters of one run."""

    geometry: Geometry = field(default_factory=Geometry)
    operation: Operation = field(default_factory=Operation)
    material: Material = field(default_factory=Material)
    contact: Contact = field(default_factory=Contact)
    solver: Solver = field(default_factory=Solver)
    feed: Feed = field(default_factory=Feed)
    flight: Flight = field(default_factory=Flight)
    hopper: Hopper = field(default_factory=Hopper)
    camera: Camera = field(default_factory=Camera)
    pattern: Pattern = field(default_factory=Pattern)
    run: Run = field(default_factory=Run)

    def replace(self, **sections: Mapping[str, Any]) -> "Config":
        """A copy with ``section={field: value}`` overrides, validated."""
        return validate(from_dict(to_dict(self), overrides=sections))


SCENES = ("particle", "single", "dual", "full")
INTEGRATORS = ("Euler", "implicitfast", "implicit", "RK4")
SOLVERS = ("CG", "PGS", "Newton")
CONES = ("elliptic", "pyramidal")

# (lower, upper, lower-inclusive, upper-inclusive) for every number; the
# cross-field rules live in validate().
_POS = (0.0, math.inf, False, False)
_NONNEG = (0.0, math.inf, True, False)
_UNIT = (0.0, 1.0, True, True)
_RANGES: dict[str, dict[str, tuple]] = {
    "geometry": {
        "disc_radius_m": (0.01, 5.0, True, True),
        "disc_tilt_deg": (0.0, 90.0, True, True),
        "tau_deg": (0.0, 180.0, False, False),
        "disc_spacing_m": _POS,
        "blades_per_disc": (1, 16, True, True),
        "blade_root_radius_m": _NONNEG,
        "blade_height_m": _POS,
        "blade_thickness_m": _POS,
        "disc_thickness_m": _POS,
        "disc_height_m": _POS,
    },
    "operation": {"speed_rpm": (0.0, 5000.0, False, True),
                  "travel_speed_mps": (0.0, 50.0, True, True),
                  "spin_kp": _POS},
    "material": {"particle_density_kgpm3": _POS, "reference_particle_mass_kg": _POS,
                 "steel_density_kgpm3": _POS, "gravity_mps2": (0.0, 100.0, True, True),
                 "air_density_kgpm3": _NONNEG},
    "contact": {"steel_friction": (0.0, 5.0, True, True), "steel_restitution": _UNIT,
                "particle_friction": (0.0, 5.0, True, True), "particle_restitution": _UNIT,
                "soil_friction": (0.0, 5.0, True, True), "soil_restitution": _UNIT,
                "friction_timeconst_s": _POS, "solimp_width_m": _POS, "recovery_timeconst_s": _NONNEG,
                "impedance": (0.0001, 0.9999, True, True), "particle_impedance": (0.0001, 0.9999, True, True),
                "steel_layer_impedance": (0.0001, 0.9999, True, True), "steel_layer_width_m": _POS},
    "solver": {"timestep_s": (1e-6, 4e-4, True, True), "iterations": (1, 10000, True, True),
               "max_penetration_ratio": (0.0, 10.0, False, True), "max_squeeze_ratio": (0.0, 10.0, False, True),
               "guard_interval_steps": (1, 10000, True, True)},
    "feed": {"feed_rate_kgps": (0.0, 100.0, False, True),
             "parcels_per_second": (1.0, 1e6, True, True),
             "feed_phi_deg": (0.0, 360.0, True, True), "feed_radius_m": _NONNEG,
             "feed_spread_m": _NONNEG, "inlet_gap_m": _NONNEG, "inlet_speed_mps": _NONNEG,
             "pool_size": (0, 1_000_000, True, True)},
    "flight": {"drag_coefficient": _NONNEG, "handoff_clearance_m": _NONNEG},
    "hopper": {"width_m": _POS, "depth_m": _POS, "height_m": _POS,
               "outlet_height_m": _POS, "outlet_width_m": _POS, "outlet_offset_m": _NONNEG,
               "wall_thickness_m": _POS, "baffle_open_time_s": _NONNEG, "baffle_opening_m": _POS,
               "baffle_open_duration_s": _NONNEG, "fill_time_s": _NONNEG,
               "parcel_diameter_m": (0.001, 0.2, True, True), "timestep_s": (1e-5, 2e-3, True, True),
               "contact_timeconst_s": _POS, "solver_tolerance": (1e-12, 0.1, True, True),
               "sleep_tolerance_mps": _NONNEG, "conveyor_speed_mps": (0.0, 5.0, True, True)},
    "camera": {"distance_m": _POS, "height_m": (-10.0, 10.0, True, True),
               "fovy_deg": (1.0, 170.0, True, True), "view_height_m": _POS,
               "lateral_m": (-100.0, 100.0, True, True), "min_dot_px": (0.0, 100.0, True, True),
               "width_px": (16, 8192, True, True),
               "height_px": (16, 8192, True, True), "snapshot_after_s": _NONNEG},
    "pattern": {"tray_width_m": (0.01, 10.0, True, True), "tray_spacing_m": (0.01, 10.0, True, True),
                "tray_length_m": _POS, "bin_m": (0.001, 10.0, True, True), "map_cell_m": (0.01, 100.0, True, True),
                "width_min_m": (0.02, 1000.0, True, True), "width_max_m": (0.02, 1000.0, True, True),
                "width_step_m": (0.001, 1000.0, True, True)},
    "run": {"duration_s": (0.0, 600.0, False, True), "seed": (0, 2**32 - 1, True, True)},
}
LANDINGS_TIMINGS = ("steady", "measured")
_CHOICES = {("run", "scene"): SCENES, ("solver", "integrator"): INTEGRATORS,
            ("solver", "solver"): SOLVERS, ("contact", "cone"): CONES,
            ("feed", "landings_timing"): LANDINGS_TIMINGS}


def _describe(lo, hi, lo_inc, hi_inc) -> str:
    return f"{'[' if lo_inc else '('}{lo}, {hi}{']' if hi_inc else ')'}"


def _fail(section: str, name: str, value: Any, allowed: str) -> None:
    raise ParameterError(f"{section}.{name} = {value!r} is out of range; allowed: {allowed}")


def validate(config: Config) -> Config:
    """Check every value of ``config``; raise :class:`ParameterError` naming the first bad one.

    Returns ``config`` unchanged so the call can be chained.
    """
    for section, ranges in _RANGES.items():
        part = getattr(config, section)
        for name, (lo, hi, lo_inc, hi_inc) in ranges.items():
            v = getattr(part, name)
            ok = math.isfinite(v) and (v >= lo if lo_inc else v > lo) and (v <= hi if hi_inc else v < hi)
            if not ok:
                _fail(section, name, v, _describe(lo, hi, lo_inc, hi_inc))
    for (section, name), choices in _CHOICES.items():
        v = getattr(getattr(config, section), name)
        if v not in choices:
            _fail(section, name, v, "one of " + ", ".join(choices))
    g, m, s = config.geometry, config.material, config.solver
    if g.blade_root_radius_m >= g.disc_radius_m:
        _fail("geometry", "blade_root_radius_m", g.blade_root_radius_m,
              f"[0, disc_radius_m = {g.disc_radius_m}) (the blade must fit on the disc)")
    if g.disc_spacing_m < 2 * g.disc_radius_m * math.cos(math.radians(g.disc_tilt_deg)) + g.disc_thickness_m:
        _fail("geometry", "disc_spacing_m", g.disc_spacing_m,
              "large enough that the tilted discs do not intersect: >= 2·R·cos α + disc thickness")
    if len(m.size_classes_mm) != len(m.mass_fractions) or not m.size_classes_mm:
        _fail("material", "mass_fractions", m.mass_fractions,
              f"one fraction per size class ({len(m.size_classes_mm)} classes)")
    if any(d <= 0 or not math.isfinite(d) for d in m.size_classes_mm):
        _fail("material", "size_classes_mm", m.size_classes_mm, "positive diameters")
    if any(f < 0 for f in m.mass_fractions) or sum(m.mass_fractions) <= 0:
        _fail("material", "mass_fractions", m.mass_fractions, "non-negative, summing to > 0")
    # The one-step damper of the contact model (solref = (0, -(1+e)/dt)) needs
    # the contact to resolve within a step: the friction time constant must
    # span at least two steps or MuJoCo clamps it and friction goes wrong.
    if 0 < config.contact.recovery_timeconst_s < 5 * s.timestep_s:
        _fail("contact", "recovery_timeconst_s", config.contact.recovery_timeconst_s,
              f"0 (off) or >= 5 * solver.timestep_s = {5 * s.timestep_s:g} s (it must be slow next to the damper)")
    if config.contact.friction_timeconst_s < 2 * s.timestep_s:
        _fail("contact", "friction_timeconst_s", config.contact.friction_timeconst_s,
              f">= 2 * solver.timestep_s = {2 * s.timestep_s:g} s")
    _check_pattern(config.pattern)
    if config.feed.landings_file:
        _check_landings(config)
    return config


def _check_pattern(p: Pattern) -> None:
    if p.tray_width_m > p.tray_spacing_m:
        _fail("pattern", "tray_width_m", p.tray_width_m, f"<= pattern.tray_spacing_m = {p.tray_spacing_m:g} "
              f"(trays side by side at most)")
    if p.width_min_m < 2 * p.tray_spacing_m:
        _fail("pattern", "width_min_m", p.width_min_m, f">= 2 * pattern.tray_spacing_m = {2 * p.tray_spacing_m:g} "
              f"(a bout's width must hold two trays)")
    if p.width_max_m < p.width_min_m:
        _fail("pattern", "width_max_m", p.width_max_m, f">= pattern.width_min_m = {p.width_min_m:g}")
    if not p.cv_limits_pct or any(not (0 < v <= 100) for v in p.cv_limits_pct):
        _fail("pattern", "cv_limits_pct", p.cv_limits_pct, "one or more limits in (0, 100] %")


def _check_landings(config: Config) -> None:
    """``feed.landings_file``: a readable landing set whose sizes are this run's size classes."""
    path = config.feed.landings_file
    if config.run.scene not in ("single", "dual"):
        _fail("feed", "landings_file", path, f"'' for scene {config.run.scene!r} (only the single and dual "
              f"scenes have inlets; the full scene is fed by its hopper)")
    try:
        landings = read_landings(path)
    except ValueError as exc:
        raise ParameterError(f"feed.landings_file = {path!r} is not a usable landing set: {exc}") from None
    classes = np.asarray(config.material.size_classes_mm, float) / 1000
    known = np.isclose(landings.diameter_m[:, None], classes[None, :], rtol=1e-6, atol=0).any(axis=1)
    if not known.all():
        _fail("feed", "landings_file", path, f"a landing set whose diameters are material.size_classes_mm "
              f"(it holds {1000 * landings.diameter_m[~known][0]:g} mm)")
    f = config.feed
    parcel = f.feed_rate_kgps / 2 / f.parcels_per_second  # as feeding.parcel_mass_kg
    if f.landings_timing == "measured" and not np.allclose(landings.mass_kg, parcel, rtol=1e-3, atol=0):
        _fail("feed", "parcels_per_second", f.parcels_per_second,
              f"feed.feed_rate_kgps / 2 / {landings.mass_kg.mean():.6g} kg (a replayed landing set's parcels keep "
              f"the mass they were measured with)")


def _coerce(section: str, name: str, typ: Any, value: Any) -> Any:
    origin = typing.get_origin(typ)
    try:
        if typ is bool:
            if isinstance(value, str):
                if value.lower() in ("1", "true", "yes", "on"):
                    return True
                if value.lower() in ("0", "false", "no", "off"):
                    return False
                raise ValueError
            if not isinstance(value, bool):
                raise ValueError
            return value
        if typ is int:
            if isinstance(value, bool) or (isinstance(value, float) and not value.is_integer()):
                raise ValueError
            return int(value)
        if typ is float:
            if isinstance(value, bool):
                raise ValueError
            return float(value)
        if typ is str:
            return str(value)
        if origin is tuple:
            if isinstance(value, str):
                value = [v for v in value.split(",") if v.strip()]
            return tuple(float(v) for v in value)
    except (TypeError, ValueError):
        raise ParameterError(f"{section}.{name} = {value!r} is not a valid {getattr(typ, '__name__', typ)}") from None
    raise TypeError(f"unsupported parameter type {typ}")


def from_dict(data: Mapping[str, Any], *, overrides: Mapping[str, Mapping[str, Any]] | None = None) -> Config:
    """Build a :class:`Config` from nested ``{section: {field: value}}`` mappings.

    Unknown sections or fields raise :class:`ParameterError`. Not validated.
    """
    hints = typing.get_type_hints(Config)
    merged: dict[str, dict[str, Any]] = {}
    for source in (data, overrides or {}):
        for section, values in source.items():
            if section not in hints:
                raise ParameterError(f"unknown section [{section}]; allowed: {', '.join(hints)}")
            if not isinstance(values, Mapping):
                raise ParameterError(f"[{section}] must be a table of parameters")
            merged.setdefault(section, {}).update(values)
    parts = {}
    for section, cls in hints.items():
        fields = {f.name: f for f in dataclasses.fields(cls)}
        types = typing.get_type_hints(cls)
        kwargs = {}
        for name, value in merged.get(section, {}).items():
            if name not in fields:
                raise ParameterError(f"unknown parameter {section}.{name}; allowed: {', '.join(fields)}")
            kwargs[name] = _coerce(section, name, types[name], value)
        parts[section] = cls(**kwargs)
    return Config(**parts)


def to_dict(config: Config) -> dict[str, dict[str, Any]]:
    """Nested plain dict of every parameter (tuples become lists)."""
    out = {}
    for f in dataclasses.fields(config):
        part = dataclasses.asdict(getattr(config, f.name))
        out[f.name] = {k: list(v) if isinstance(v, tuple) else v for k, v in part.items()}
    return out


def load_config(path: str | Path | None = None, *,
                overrides: Mapping[str, Mapping[str, Any]] | None = None) -> Config:
    """Defaults, updated by the TOML file at ``path``, then by ``overrides``; validated."""
    data: dict[str, Any] = {}
    if path is not None:
        p = Path(path)
        try:
            data = tomllib.loads(p.read_text())
        except FileNotFoundError:
            raise ParameterError(f"config file {p} does not exist") from None
        except tomllib.TOMLDecodeError as exc:
            raise ParameterError(f"config file {p} is not valid TOML: {exc}") from None
        # A file a config names lives beside it (a run directory's config.toml and its landing set).
        feed = data.get("feed")
        if isinstance(feed, dict) and isinstance(feed.get("landings_file"), str) and feed["landings_file"]:
            feed["landings_file"] = str(p.parent / feed["landings_file"])
    return validate(from_dict(data, overrides=overrides))


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return repr(v)


def to_toml(config: Config) -> str:
    """TOML text that :func:`load_config` reads back to an equal :class:`Config`."""
    lines = ["# spreader-mj parameters: `spreader-mj run --config THIS_FILE` repeats the run"]
    for section, values in to_dict(config).items():
        lines.append(f"\n[{section}]")
        lines.extend(f"{k} = {_toml_value(v)}" for k, v in values.items())
    return "\n".join(lines) + "\n"
