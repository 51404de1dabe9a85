"""Typed, immutable parameters of a spreader simulation.

Every value of ``../shared/SPEC.md`` is a field here with the SPEC's value as
its default; every SPEC *assumption* is a named field too, so a study can vary
it. Units are in the field names; each numeric or named field carries its
allowed values (:func:`~spreader_mj.config.rules.bounded`,
:func:`~spreader_mj.config.rules.one_of`), which every check reads.
Validation happens once, in :func:`validate`, called by :func:`load_config`
and by the command line; the rest of the package trusts a :class:`Config` it
is handed. ``docs/parameters.md`` tells how the defaults were measured.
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
import tomli_w

from spreader_mj.config.landings import DEFAULT_LANDINGS, LandingSet, read_landings
from spreader_mj.config.shipped import landings_beside, resolve_config_path, resolve_landings_path, shipped_names
from spreader_mj.config.rules import (NONNEGATIVE, POSITIVE, UNIT, Bounds, ParameterError, bounded, check_fields,
                                      components, one_of, out_of_range, shown)

SCENES = ("particle", "single", "dual", "full")
INTEGRATORS = ("Euler", "implicitfast", "implicit", "RK4")
SOLVERS = ("CG", "PGS", "Newton")
CONES = ("elliptic", "pyramidal")
LANDINGS_TIMINGS = ("steady", "measured")
ROLLING = Bounds(0.0, 1.0)
"""Allowed DEM rolling-friction coefficients μ_r: 1 already holds a sphere on a 45° incline."""
MAX_SOIL_ROLLING_CLASSES = 30
"""Size classes that soil rolling friction can serve: each has its own ground plane, touched through
its own collision bit (2…31; bits 0 and 1 are taken)."""


def rpm_to_radps(speed_rpm: float) -> float:
    """Angular speed in rad/s of ``speed_rpm`` revolutions per minute.

    ``rpm * π / 30``; ``rpm * 2π / 60`` is the same float (doubling is exact in
    binary floating point), so either form gives bit-identical runs.
    """
    return speed_rpm * math.pi / 30


@dataclass(frozen=True)
class Geometry:
    """The throwing unit (SPEC §3). Lengths in metres, angles in degrees."""

    disc_radius_m: float = bounded(0.25, 0.01, 5.0)
    """Radius R of each disc; the blades end at its rim."""
    disc_tilt_deg: float = bounded(75.0, 0.0, 90.0)
    """Tilt α of each disc from the horizontal."""
    tau_deg: float = bounded(80.0, 0.0, 180.0, lo_inclusive=False, hi_inclusive=False)
    """Blade–disc angle τ: 90° stands the blade perpendicular to the disc."""
    disc_spacing_m: float = bounded(0.32, POSITIVE)
    """Distance Lp between the two disc centres along x."""
    blades_per_disc: int = bounded(4, 1, 16)
    """Blades on each disc, evenly spaced."""
    blade_root_radius_m: float = bounded(0.04, NONNEGATIVE)
    """Assumption: the blades span from this radius to the rim."""
    blade_height_m: float = bounded(0.06, POSITIVE)
    """Assumption: blade height h_b off the disc face, along the blade plane."""
    blade_thickness_m: float = bounded(0.004, POSITIVE)
    """Assumption: thickness of each blade plate."""
    disc_thickness_m: float = bounded(0.005, POSITIVE)
    """Assumption: thickness of each disc plate."""
    disc_height_m: float = bounded(1.0, POSITIVE)
    """Assumption: height H of the disc centres above the ground (z = -H)."""
    housing: bool = False
    """Assumption: the ejection-chamber housing is off unless a scene needs it."""


@dataclass(frozen=True)
class Operation:
    """How the machine is run."""

    speed_rpm: float = bounded(700.0, 0.0, 5000.0, lo_inclusive=False)
    """Disc speed in revolutions per minute (:attr:`omega_radps` in rad/s)."""
    travel_speed_mps: float = bounded(3.6, 0.0, 50.0)
    """Machine travel speed; +x is rear, so the machine moves toward -x."""
    spin_kp: float = bounded(200.0, POSITIVE)
    """Velocity-servo gain of each disc's spin actuator (N·m·s/rad)."""

    @property
    def omega_radps(self) -> float:
        """Disc speed in rad/s (``speed_rpm`` converted by :func:`rpm_to_radps`)."""
        return rpm_to_radps(self.speed_rpm)


@dataclass(frozen=True)
class Material:
    """Particles and their surroundings (SPEC §3 and the DEM table)."""

    particle_density_kgpm3: float = bounded(800.0, POSITIVE)
    """Density of the fertilizer granules."""
    reference_particle_mass_kg: float = bounded(4e-4, POSITIVE)
    """Mass of the single-particle model's particle."""
    size_classes_mm: tuple[float, ...] = (1.25, 3.75, 7.5, 12.5, 25.0)
    """Simulated sphere diameters of the sieve classes."""
    mass_fractions: tuple[float, ...] = (0.4160, 0.2615, 0.1515, 0.1440, 0.0270)
    """Mass fraction of each size class (normalised on use)."""
    steel_density_kgpm3: float = bounded(7900.0, POSITIVE)
    """Density of discs, blades and hopper (their inertia under the spin servo)."""
    gravity_mps2: float = bounded(9.81, 0.0, 100.0)
    air_density_kgpm3: float = bounded(1.2, NONNEGATIVE)
    """Density of the air the particles fly through (drag and Magnus forces)."""


@dataclass(frozen=True)
class Contact:
    """Contact model per pair (friction μ, normal restitution e, rolling friction μ_r).

    MuJoCo has no JKR cohesion; the study's surface energies are not modelled.
    Rolling friction is off (0) by default; ``configs/study_dem.toml`` holds the
    study's whole DEM table.
    The solver settings are the calibrated defaults (``tools/calibrate_contact.py``,
    ``docs/contact_calibration.md``); what they rest on is ``docs/parameters.md#contact``.
    """

    steel_friction: float = bounded(0.11, 0.0, 5.0)
    """Coulomb friction μ of particle–steel contacts: the single-particle model's k_f (the DEM table's
    static friction with steel is 0.70, ``configs/study_dem.toml``)."""
    steel_restitution: float = bounded(0.6, UNIT)
    steel_rolling_friction: float = bounded(0.0, ROLLING)
    """DEM rolling friction μ_r of particle–steel contacts: a torque of at most μ_r·R·N against the
    sphere's rotation (R its radius, N the normal force). 0: not modelled, condim 3; above 0 the
    contacts get MuJoCo's condim 6 with rolling and torsional coefficients μ_r·R per size class
    (``docs/contact_calibration.md#rolling-friction``)."""
    particle_friction: float = bounded(0.65, 0.0, 5.0)
    particle_restitution: float = bounded(0.6, UNIT)
    particle_rolling_friction: float = bounded(0.0, ROLLING)
    """DEM rolling friction μ_r of particle–particle contacts, as ``steel_rolling_friction``; MuJoCo
    takes the larger sphere's μ_r·R for a pair of unequal spheres."""
    soil_friction: float = bounded(0.66, 0.0, 5.0)
    soil_restitution: float = bounded(0.4, UNIT)
    soil_rolling_friction: float = bounded(0.0, ROLLING)
    """DEM rolling friction μ_r of particle–soil contacts, as ``steel_rolling_friction`` (one ground
    plane per size class carries its μ_r·R)."""
    particle_collisions: bool = True
    """Particle–particle contacts; they shape the stream, so on by default."""
    friction_timeconst_s: float = bounded(1.75e-4, POSITIVE)
    """Time constant of the friction constraint (``solreffriction``): 3.5 default steps, so that
    impacts take the Coulomb tangential impulse. It does not scale with the step: keep it at
    ~3.5·``solver.timestep_s``, at least 2 steps (``docs/parameters.md#contact``)."""
    recovery_timeconst_s: float = bounded(0.0, NONNEGATIVE)
    """Time over which a weak contact stiffness would push an overlap out; 0 (off) by default, as
    any stiffness spoils the restitution of fast impacts (``docs/parameters.md#contact``).
    Else at least 5 ``solver.timestep_s``."""
    steel_layer_impedance: float = bounded(0.1, 0.0001, 0.9999)
    """solimp d0 of particle–steel contacts: a thin soft layer (impedance rising from this
    value to ``impedance`` over ``steel_layer_width_m``) stops a particle sliding on a blade
    from hopping (``docs/parameters.md#contact``). Set it equal to ``impedance`` to remove
    the layer."""
    steel_layer_width_m: float = bounded(1e-5, POSITIVE)
    """Depth of the soft layer of steel contacts (solimp width of the steel pairs)."""
    solimp_width_m: float = bounded(0.001, POSITIVE)
    """solimp width of every contact but the particle–steel pairs (whose is ``steel_layer_width_m``)."""
    impedance: float = bounded(0.995, 0.0001, 0.9999)
    """solimp d0 = dwidth of the steel (beyond its soft layer) and soil contacts: close to 1
    makes the one-step damper nearly rigid."""
    particle_impedance: float = bounded(0.995, 0.0001, 0.9999)
    """solimp d0 = dwidth of particle–particle contacts. Their constraint leaks (1 - d) of the
    load times the mass ratio, so a small sphere pressed by a large one is squeezed in; nearer
    1 the leak shrinks but the stiffer constraint makes energy in crowds of mixed sizes
    (``docs/parameters.md#contact``)."""
    cone: str = one_of("elliptic", CONES)
    """Friction cone: "elliptic" (honours the friction time constant) or "pyramidal"."""
    speculative: bool = True
    """MuJoCo 4 speculative contacts, on by default: without them the smallest spheres overlap
    by more than their radius in one step at stream speeds (``docs/parameters.md#contact``)."""


@dataclass(frozen=True)
class Solver:
    """MuJoCo integration settings and the guards that stop a run gone wrong.

    Their error against run time is ``docs/accuracy.md``; what the defaults
    rest on is ``docs/parameters.md#solver``.
    """

    timestep_s: float = bounded(5e-5, 1e-6, 4e-4)
    """MuJoCo step of the unit's model: small enough that the smallest sphere met by a blade
    does not sink deep into it (``docs/parameters.md#solver``)."""
    integrator: str = one_of("implicitfast", INTEGRATORS)
    """MuJoCo integrator."""
    solver: str = one_of("Newton", SOLVERS)
    """MuJoCo constraint solver; Newton is the cheapest on a loaded unit
    (``docs/parameters.md#solver``)."""
    iterations: int = bounded(50, 1, 10000)
    """Most constraint-solver iterations per step."""
    max_penetration_ratio: float = bounded(3.0, 0.0, 10.0, lo_inclusive=False)
    """Guard: stop when a particle sinks deeper than this fraction of its radius into steel
    or the ground (true overlap from the geometry, looked at every 0.1 ms); a centre that
    crosses a blade's mid-plane is the tunnelling guard's (``docs/parameters.md#solver``)."""
    max_squeeze_ratio: float = bounded(2.0, 0.0, 10.0, lo_inclusive=False)
    """Guard: stop when two particles overlap by more than this fraction of the smaller one's
    radius; at 2 the smaller sphere is wholly inside the larger (``contact.particle_impedance``
    sets how far they are squeezed, ``docs/parameters.md#solver``)."""
    max_removed_mass_fraction: float = bounded(0.001, 0.0, 1.0)
    """Guard: a particle the tunnelling, penetration or energy guard finds at fault alone is
    removed (booked in the events and ``mass_balance_kg.removed``) and the run goes on, until
    the removed mass exceeds this fraction of the run's feed; then that guard stops the run.
    0: stop on the first (``docs/parameters.md#solver``)."""
    guard_interval_steps: int = bounded(80, 1, 10000)
    """Steps between bookkeeping rounds (feed, events, hand-off, drag, the guards of lasting
    states: non_finite, energy): 4 ms at the default step. The tunnelling and penetration
    guards look every 0.1 ms whatever this is (``docs/parameters.md#solver``)."""


@dataclass(frozen=True)
class Feed:
    """How particles reach the throwing unit."""

    feed_rate_kgps: float = bounded(6.0, 0.0, 100.0, lo_inclusive=False)
    """Mass feed rate of both discs together."""
    parcels_per_second: float = bounded(1000.0, 1.0, 1e6)
    """Simulated parcels per second per disc; each carries the mass it stands for."""
    feed_phi_deg: float = bounded(95.0, 0.0, 360.0)
    """Assumption, release box only (``landings_file = ""``): angle φ_f on the face where the feed
    lands (0° top, 90° far side)."""
    feed_radius_m: float = bounded(0.08, NONNEGATIVE)
    """Assumption, release box only: radius r_f on the face where the feed lands."""
    feed_spread_m: float = bounded(0.03, NONNEGATIVE)
    """Half-width of the square inlet patch around the feed point (along the face's radial and
    tangential directions)."""
    inlet_gap_m: float = bounded(0.03, NONNEGATIVE)
    """Gap between a released sphere and the face (along x′) at the release box's near side."""
    inlet_height_m: float = bounded(0.0, NONNEGATIVE)
    """Height of the release box above the face, along x′ (the face normal, "height above the
    face" as in the landing sets): releases are spread uniformly over the patch and over heights
    inlet_gap_m … inlet_gap_m + inlet_height_m, so a falling stream, which moves mostly along the
    nearly upright face, crosses the box through a cross-section of 2·feed_spread_m by about
    inlet_height_m instead of the patch's thin edge. 0 (default): the square patch (one plane);
    0.03 with the measured free fall of inlet_velocity_mps's docstring."""
    inlet_velocity_mps: tuple[float, float, float] = components((2.4148145657226707, 0.0, -0.6470476127563018),
                                                                -20.0, 20.0)
    """Velocity (x, y, z) of released parcels in world axes, as fed to the +x disc (disc_px);
    the -x disc's inlet is its mirror image through x = 0, so it gets (-x, y, z), just as the
    disc axes x′, y′, z′ of the two discs mirror each other (landing sets are mirrored the same
    way). Default: 2.5 m/s along −x′ (toward the face, 2.5·(sin α, 0, −cos α) at the default
    tilt α = 75°), the patch's release before this vector existed. The free fall from the
    hopper outlet measured on the ``full`` scene is (0.17, −0.28, −2.50) m/s: the mass-weighted
    mean arrival velocity of its steady window (default hopper, fill 0.6 s, opening at 0.4 s,
    398 arrivals, standard deviations (0.23, 0.26, 0.43); docs/parameters.md), 2.5 m/s down,
    a fall of about 0.32 m, slightly outward (+x on disc_px) and toward the far side (−y). It
    is not the box's default, which keeps the release its figures were measured with: the
    physical default feed is the landing set (landings_file; docs/parameters.md)."""
    pulsed: bool = False
    """Release in step with the blades instead of continuously."""
    pulse_blade_phase_deg: float = bounded(45.0, 0.0, 360.0, hi_inclusive=False)
    """With pulsed: how far (deg) the last blade has turned past the feed point φ_f when a pulse
    starts, taken modulo the blade spacing 360/blades_per_disc (45: the blades midway, at 4 blades)."""
    pulse_duty: float = bounded(0.2, UNIT)
    """With pulsed: the share of each blade-passing period over which a pulse's parcels are
    released (0: all at once, an instantaneous pulse)."""
    landings_file: str = DEFAULT_LANDINGS
    """A measured landing set (``feed_landings.npz`` of a ``full`` run, :mod:`spreader_mj.config.landings`)
    the inlets of the single and dual scenes draw from: each parcel's size, release position and
    velocity are one measured arrival state of its disc, in that disc's axes, so a set measured
    on one disc feeds the other mirrored. Default: the set measured once on the ``full`` scene
    and shipped with the package (``configs/full_feed_landings.npz``, which names the shipped file
    wherever no such file exists; docs/full_machine.md): the cheap scenes are fed as the
    hopper feeds the discs, and reproduce the full machine's exit speed, elevation and fan edges.
    It holds the default size classes only, and the box fields (:data:`BOX_FIELDS`) do nothing
    with it; both are refused. Empty: the release box (feed_phi_deg, feed_radius_m,
    feed_spread_m, inlet_gap_m, inlet_height_m, inlet_velocity_mps), the reference study's feed
    point (sweep preset ``study``). A relative path in a TOML file is relative to that file's
    directory. The full and particle scenes ignore the default and refuse any other set."""
    landings_timing: str = one_of("steady", LANDINGS_TIMINGS)
    """With landings_file: "steady" releases at parcels_per_second (continuous or pulsed) states
    resampled (mass-weighted, with replacement) from the set's steady window; "measured" replays
    every state of the set at its measured time after the full run's spreading start (its flow's
    delay, rise and fall included; parcels_per_second must then give the set's parcel mass)."""
    pool_size: int = bounded(0, 0, 1_000_000)
    """Particle bodies pre-allocated per disc; 0 sizes the pool from the feed's expected demand and
    regrows a size class that runs dry (the run restarts with the same result). A set size is kept:
    running dry stops the run."""


@dataclass(frozen=True)
class Flight:
    """Flight through the air after the throwing unit."""

    drag: bool = True
    """Air drag on flying particles (the study's own runs had none: sweep preset ``study``)."""
    drag_coefficient: float = bounded(0.44, NONNEGATIVE)
    """Drag coefficient C_d of a sphere."""
    magnus: bool = False
    """Magnus lift of spinning particles."""
    handoff: bool = True
    """Carry particles that can no longer touch the unit outside MuJoCo."""
    handoff_clearance_m: float = bounded(0.05, NONNEGATIVE)
    """Distance outside the unit's reach at which a particle is handed off."""


@dataclass(frozen=True)
class Hopper:
    """Assumption: hopper over the gap between the discs (scene ``full``).

    The study gives no hopper dimension: every one is an assumption, drawn in
    ``docs/full_machine.md``. The pile is simulated by :mod:`spreader_mj.sim.hopper`.
    """

    width_m: float = bounded(0.30, POSITIVE)
    """Inside length along x."""
    depth_m: float = bounded(0.25, POSITIVE)
    """Inside length along y."""
    height_m: float = bounded(0.40, POSITIVE)
    outlet_height_m: float = bounded(0.35, POSITIVE)
    """Height of the hopper's floor (its top face) above the disc centres."""
    outlet_width_m: float = bounded(0.12, POSITIVE)
    """Width (along x) of each outlet slot in the floor; a slot runs the hopper's depth."""
    outlet_offset_m: float = bounded(0.09, NONNEGATIVE)
    """Distance of each of two outlet slots' centre lines from the central plane x = 0,
    one slot over each disc's bladed face; 0 makes one central slot over the gap (most of
    whose material falls between the discs' lower edges)."""
    wall_thickness_m: float = bounded(0.005, POSITIVE)
    baffle_open_time_s: float = bounded(2.0, NONNEGATIVE)
    """When the baffle starts to open: the spreading starts (study: 2 s)."""
    baffle_opening_m: float = bounded(0.10, POSITIVE)
    """How far the baffle slides along +y: it uncovers the slots from their far (-y) end
    over this length (at most depth_m); it sets the outlet's flow."""
    baffle_open_duration_s: float = bounded(0.05, NONNEGATIVE)
    """Time the baffle takes to slide open (at constant speed)."""
    fill_time_s: float = bounded(2.0, NONNEGATIVE)
    """Parcels are generated in the hopper from t = 0 until this time at feed.feed_rate_kgps
    (study: 0-2 s at 6 kg/s); generation goes on after the baffle opens if this is later."""
    parcel_diameter_m: float = bounded(0.025, 0.001, 0.2)
    """Requested diameter of the coarse parcels the pile is made of; rounded so that one
    carries a whole number k >= 1 of the unit's parcels (k · parcel mass = its sphere's mass).
    Default 0.025 (k = 2, 24.3 mm at 3 g unit parcels): the pile the shipped default feed of the
    cheap scenes was measured with, at a third of the finer pile's cost; the outlet flow is not
    converged in this size (docs/full_machine.md; the finer 0.02: ``configs/fine_hopper.toml``)."""
    timestep_s: float = bounded(1e-3, 1e-5, 2e-3)
    """Step of the hopper's own MuJoCo model (the pile needs no blade-sized step); default 1 ms
    with the default pile (0.5 ms with ``configs/fine_hopper.toml``'s)."""
    contact_timeconst_s: float = bounded(2e-3, POSITIVE)
    """Time constant of the pile's soft contacts (solref, critically damped); >= 2 timestep_s."""
    solver_tolerance: float = bounded(1e-4, 1e-12, 0.1)
    """Constraint solver tolerance of the hopper model (CG); tighter costs more for the same
    pile (``docs/parameters.md#hopper``)."""
    sleep_tolerance_mps: float = bounded(0.01, NONNEGATIVE)
    """Speed below which a settled island of the pile may sleep (MuJoCo sleeping)."""
    conveyor_speed_mps: float = bounded(0.0, 0.0, 5.0)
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

    distance_m: float = bounded(50.0, POSITIVE)
    """Distance along +y from the discs; 50 m stands beyond every parcel of a 1-2 s run."""
    height_m: float = bounded(1.25, -10.0, 10.0)
    """Height of the camera above the disc centres (orthographic: the view's centre)."""
    fovy_deg: float = bounded(40.0, 1.0, 170.0)
    """Vertical field of view of a perspective camera."""
    orthographic: bool = True
    view_height_m: float = bounded(2.6, POSITIVE)
    """Height of an orthographic view in metres (fovy_deg is then unused)."""
    lateral_m: float = bounded(0.0, -100.0, 100.0)
    """World x of the camera (0: on the central plane between the discs)."""
    min_dot_px: float = bounded(3.0, 0.0, 100.0)
    """Smallest drawn particle diameter in pixels (real particles are often sub-pixel); too small
    a dot shifts the image's fan edges (``docs/parameters.md#camera``)."""
    equal_dots: bool = True
    """Draw every parcel min_dot_px across whatever its size: parcels carry equal mass, so the
    image's brightness follows mass density (true sizes would weight the few 25 mm parcels
    ~20x by area); False: true diameter, at least min_dot_px."""
    width_px: int = bounded(1280, 16, 8192)
    """Image width."""
    height_px: int = bounded(960, 16, 8192)
    """Image height."""
    snapshot_after_s: float = bounded(1.0, NONNEGATIVE)
    """Snapshot time after spreading starts."""


@dataclass(frozen=True)
class Pattern:
    """The spread pattern on the field (:mod:`spreader_mj.measure.pattern`, ``docs/pattern.md``).

    Defaults: the test-hall layout of ISO 5690-1 / EN 13739-2, a continuous row of 0.5 m × 0.5 m
    collecting trays across the track, and the usual CV limits of 15 % and 25 %.
    """

    tray_width_m: float = bounded(0.5, 0.01, 10.0)
    """Width of a collecting tray across the track."""
    tray_spacing_m: float = bounded(0.5, 0.01, 10.0)
    """Centre-to-centre distance of neighbouring trays; equal to tray_width_m: a continuous row."""
    tray_length_m: float = bounded(0.5, POSITIVE)
    """Length of a tray along the travel direction (scales the tray masses only)."""
    bin_m: float = bounded(0.25, 0.001, 10.0)
    """Strip width of the transverse distribution written to transverse.csv."""
    map_cell_m: float = bounded(0.5, 0.01, 100.0)
    """Cell size of the deposit map."""
    width_min_m: float = bounded(4.0, 0.02, 1000.0)
    width_max_m: float = bounded(30.0, 0.02, 1000.0)
    width_step_m: float = bounded(0.5, 0.001, 1000.0)
    """Working widths W examined: width_min_m to width_max_m (inclusive) in these steps."""
    cv_limits_pct: tuple[float, ...] = (15.0, 25.0)
    """CV limits: the working width is the largest W whose CV is at most each."""


@dataclass(frozen=True)
class Run:
    """What one run simulates."""

    scene: str = one_of("single", SCENES)
    """What is simulated (``machine/model.py``): one particle on a blade, one disc, both discs,
    or the full machine with its hopper."""
    duration_s: float = bounded(2.0, 0.0, 600.0, lo_inclusive=False)
    """Simulated time."""
    seed: int = bounded(1, 0, 2**32 - 1)
    """Seed of the run's random draws (repeat r of a sweep uses seed + r)."""


@dataclass(frozen=True)
class Measure:
    """What the stream metrics rest on: a steady window of the feed, seen at many instants.

    Every stream metric counts the parcels fed in the window
    [spreading start + steady_start_s, run end - steady_end_margin_s]
    (``spreader_mj.measure.metrics.steady_window_s``).
    """

    steady_start_s: float = bounded(0.2, NONNEGATIVE)
    """Start-up left out, after spreading starts: at 700 rpm the first parcels leave the unit
    0.02-0.06 s after they are fed and cross the fan's band within 0.2 s, so by 0.2 s the
    blades carry their steady load."""
    steady_end_margin_s: float = bounded(0.25, NONNEGATIVE)
    """Parcels fed in the last steady_end_margin_s are left out: they may not yet have been thrown
    (residence on the unit <= 0.06 s at 700 rpm) or crossed the fan's band (2 m at >= 10 m/s)."""
    exposure_rate_hz: float = bounded(100.0, 1.0, 10000.0)
    """Rate of the instants the long-exposure fan composites (over the window, to the run's end):
    a parcel crosses the band in about 0.08 s, so each is seen about 8 times."""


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
    measure: Measure = field(default_factory=Measure)
    pattern: Pattern = field(default_factory=Pattern)
    run: Run = field(default_factory=Run)

    def replace(self, **sections: Mapping[str, Any]) -> "Config":
        """A copy with ``section={field: value}`` overrides, validated."""
        return validate(from_dict(to_dict(self), overrides=sections))


def _fail(section: str, name: str, value: Any, allowed_text: str) -> None:
    raise out_of_range(f"{section}.{name}", value, allowed_text)


def validate(config: Config) -> Config:
    """Check every value of ``config``; raise :class:`ParameterError` naming the first bad one.

    Each field's own range is its metadata (:mod:`spreader_mj.config.rules`);
    the rules across fields follow. Returns ``config`` unchanged so the call
    can be chained.
    """
    for f in dataclasses.fields(config):
        check_fields(getattr(config, f.name), prefix=f"{f.name}.")
    g, m, s = config.geometry, config.material, config.solver
    if g.blade_root_radius_m >= g.disc_radius_m:
        inside = NONNEGATIVE.replace(hi=g.disc_radius_m, hi_name="disc_radius_m")
        _fail("geometry", "blade_root_radius_m", g.blade_root_radius_m,
              f"{inside.text()} (the blade must fit on the disc)")
    spacing = 2 * g.disc_radius_m * math.cos(math.radians(g.disc_tilt_deg)) + g.disc_thickness_m
    if g.disc_spacing_m < spacing:
        apart = Bounds(spacing, math.inf, hi_inclusive=False, lo_name="2·R·cos α + disc thickness")
        _fail("geometry", "disc_spacing_m", g.disc_spacing_m,
              f"{apart.text()} (the tilted discs must not intersect)")
    if len(m.size_classes_mm) != len(m.mass_fractions) or not m.size_classes_mm:
        _fail("material", "mass_fractions", m.mass_fractions,
              f"one fraction per size class ({len(m.size_classes_mm)} classes)")
    if not all(POSITIVE.contains(d) for d in m.size_classes_mm):
        _fail("material", "size_classes_mm", m.size_classes_mm, f"diameters in {POSITIVE.text()}")
    if any(f < 0 for f in m.mass_fractions) or sum(m.mass_fractions) <= 0:
        _fail("material", "mass_fractions", m.mass_fractions, "non-negative, summing to > 0")
    if config.contact.soil_rolling_friction > 0 and len(m.size_classes_mm) > MAX_SOIL_ROLLING_CLASSES:
        _fail("material", "size_classes_mm", m.size_classes_mm,
              f"at most {MAX_SOIL_ROLLING_CLASSES} classes with contact.soil_rolling_friction > 0")
    # The one-step damper of the contact model (solref = (0, -(1+e)/dt)) needs
    # the contact to resolve within a step: the friction time constant must
    # span at least two steps or MuJoCo clamps it and friction goes wrong.
    if 0 < config.contact.recovery_timeconst_s < 5 * s.timestep_s:
        slow = Bounds(5 * s.timestep_s, math.inf, hi_inclusive=False, lo_name="5 * solver.timestep_s")
        _fail("contact", "recovery_timeconst_s", config.contact.recovery_timeconst_s,
              f"0 (off) or {slow.text()} (it must be slow next to the damper)")
    if config.contact.friction_timeconst_s < 2 * s.timestep_s:
        steps = Bounds(2 * s.timestep_s, math.inf, hi_inclusive=False, lo_name="2 * solver.timestep_s")
        _fail("contact", "friction_timeconst_s", config.contact.friction_timeconst_s, steps.text())
    _check_pattern(config.pattern)
    if inlet_landings(config) is not None:
        _check_landings(config)
        _check_box_unused(config.feed)
    elif config.feed.landings_file not in ("", DEFAULT_LANDINGS):  # a set named for a scene without inlets
        _fail("feed", "landings_file", config.feed.landings_file, f"'' or the default {DEFAULT_LANDINGS!r} for "
              f"scene {config.run.scene!r} (only the single and dual scenes have inlets; the full scene is fed by "
              f"its hopper)")
    return config


def _check_pattern(p: Pattern) -> None:
    if p.tray_width_m > p.tray_spacing_m:
        within = Bounds(0.0, p.tray_spacing_m, lo_inclusive=False, hi_name="pattern.tray_spacing_m")
        _fail("pattern", "tray_width_m", p.tray_width_m, f"{within.text()} (trays side by side at most)")
    if p.width_min_m < 2 * p.tray_spacing_m:
        two = Bounds(2 * p.tray_spacing_m, 1000.0, lo_name="2 * pattern.tray_spacing_m")
        _fail("pattern", "width_min_m", p.width_min_m, f"{two.text()} (a bout's width must hold two trays)")
    if p.width_max_m < p.width_min_m:
        _fail("pattern", "width_max_m", p.width_max_m,
              Bounds(p.width_min_m, 1000.0, lo_name="pattern.width_min_m").text())
    limit = Bounds(0.0, 100.0, lo_inclusive=False)
    if not p.cv_limits_pct or not all(limit.contains(v) for v in p.cv_limits_pct):
        _fail("pattern", "cv_limits_pct", p.cv_limits_pct, f"one or more limits in {limit.text()} %")


INLET_SCENES = ("single", "dual")
"""The scenes whose discs are fed by inlets (:mod:`spreader_mj.sim.feeding`); the ``full`` scene's
hopper feeds its own, and the ``particle`` scene holds one sphere."""


def inlet_landings(config: Config) -> Path | None:
    """The landing set file the inlets of ``config`` draw from (``feed.landings_file`` resolved, a
    shipped name included), or None: they release from the box, or the scene has no inlets (the
    default set is then ignored, as every other ``[feed]`` value is)."""
    if not config.feed.landings_file or config.run.scene not in INLET_SCENES:
        return None
    return resolve_landings_path(config.feed.landings_file)


def inlet_landing_set(config: Config) -> LandingSet | None:
    """The landing set the inlets of ``config`` draw from, read, or None (:func:`inlet_landings`)."""
    path = inlet_landings(config)
    return None if path is None else read_landings(path)


BOX_FIELDS = ("feed_phi_deg", "feed_radius_m", "feed_spread_m", "inlet_gap_m", "inlet_height_m", "inlet_velocity_mps")
"""``[feed]`` fields of the release box, which a landing-set inlet does not read: the set gives
every parcel's position and velocity."""

BOX_ADVICE = "feed.landings_file = '' feeds through the release box instead (--set feed.landings_file=)"


def _check_box_unused(f: Feed) -> None:
    """A box field set away from its default while a landing set feeds would silently do nothing."""
    default = Feed()
    for name in BOX_FIELDS:
        if getattr(f, name) != getattr(default, name):
            raise ParameterError(
                f"feed.{name} = {shown(getattr(f, name))} does nothing while the inlets draw from the landing set "
                f"feed.landings_file = {f.landings_file!r} (the default, measured on the full machine: "
                f"docs/full_machine.md); leave feed.{name} at {shown(getattr(default, name))}, or: {BOX_ADVICE}")


def _check_landings(config: Config) -> None:
    """``feed.landings_file``: a readable landing set whose sizes are this run's size classes."""
    path = config.feed.landings_file
    try:
        landings = read_landings(path)
    except ValueError as exc:
        raise ParameterError(f"feed.landings_file = {path!r} is not a usable landing set: {exc}") from None
    classes = np.asarray(config.material.size_classes_mm, float) / 1000
    known = np.isclose(landings.diameter_m[:, None], classes[None, :], rtol=1e-6, atol=0).any(axis=1)
    if not known.all():
        held = ", ".join(f"{1000 * d:g}" for d in np.unique(landings.diameter_m))
        _fail("feed", "landings_file", path, f"a landing set whose diameters are material.size_classes_mm = "
              f"{shown(config.material.size_classes_mm)} (it holds {held} mm); to feed other sizes, measure a "
              f"set of them with `spreader-mj feed`, or: {BOX_ADVICE}")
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


def merge_tables(into: dict[str, Any], more: Mapping[str, Any]) -> dict[str, Any]:
    """Update ``into`` section by section (a non-table value is kept for :func:`from_dict` to refuse)."""
    for section, values in more.items():
        if isinstance(values, Mapping) and isinstance(into.get(section, {}), Mapping):
            into[section] = {**into.get(section, {}), **values}
        else:
            into[section] = values
    return into


def load_config(path: str | Path | None = None, *, preset: Mapping[str, Mapping[str, Any]] | None = None,
                overrides: Mapping[str, Mapping[str, Any]] | None = None) -> Config:
    """Defaults, updated by ``preset``, then by the TOML file at ``path``, then by ``overrides``; validated.

    ``preset`` is a set of ``{section: {field: value}}`` tables beneath the file
    (a sweep preset). A ``path`` that names no file but a shipped one
    (``configs/study_dem.toml``) reads that (:mod:`spreader_mj.config.shipped`). A relative ``feed.landings_file`` in the file is taken
    relative to the file's directory.
    """
    data: dict[str, Any] = merge_tables({}, preset or {})
    if path is not None:
        p = resolve_config_path(path)
        try:
            text = tomllib.loads(p.read_text())
        except FileNotFoundError:
            raise ParameterError(f"config file {p} does not exist (shipped: "
                                 f"{', '.join('configs/' + n for n in shipped_names())})") from None
        except tomllib.TOMLDecodeError as exc:
            raise ParameterError(f"config file {p} is not valid TOML: {exc}") from None
        merge_tables(data, landings_beside(text, p.parent))
    return validate(from_dict(data, overrides=overrides))


def to_toml(config: Config) -> str:
    """TOML text that :func:`load_config` reads back to an equal :class:`Config`.

    Written by ``tomli_w``, which quotes every string and writes floats that
    read back bit for bit (``repr`` is not TOML for every value).
    """
    header = "# spreader-mj parameters: `spreader-mj run --config THIS_FILE` repeats the run\n\n"
    return header + tomli_w.dumps(to_dict(config))
