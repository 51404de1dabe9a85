"""The full machine's hopper as a machine part: its geometry, derived numbers and the pile's own model.

The hopper is an assumption (SPEC §3: no dimension is given), drawn in
``docs/full_machine.md``. :func:`add_hopper` puts its shell, outlet slots and
feed baffle into a scene; :func:`build_hopper_spec` makes the *hopper model*
that holds the pile (one coarse *hopper parcel* body per parcel of the
fill), which :mod:`spreader_mj.sim.hopper` steps next to the unit's model.
"""

from __future__ import annotations

import dataclasses
import math

import mujoco

from spreader_mj.config.derived import parcel_mass_kg, sphere_mass_kg
from spreader_mj.config.params import Config, Hopper, ParameterError
from spreader_mj.config.rules import Bounds, field_bounds, out_of_range
from spreader_mj.machine.parts import PARK_HEIGHT_M, PARK_SPACING_M, steel_box

BULK_PACKING = 0.6
"""Solid fraction assumed by :func:`expected_outlet_flow_kgps` (random packing of spheres)."""


BEVERLOO_C = 1.03
"""Discharge coefficient of a slot (Myers & Sellers form of Beverloo's law), for pool sizing only."""


BEVERLOO_K = 1.5
"""Beverloo's empty-annulus coefficient (in particle diameters)."""


@dataclasses.dataclass(frozen=True)
class HopperLayout:
    """Numbers derived from the parameters.

    Attributes:
      fine_per_parcel: k, unit parcels per hopper parcel.
      parcel_mass_kg: real mass of a hopper parcel (k · unit parcel mass).
      parcel_diameter_m: its diameter (rounded so its sphere has exactly that mass).
      unit_parcel_mass_kg: real mass of a unit parcel.
      generated: hopper parcels generated over the run (the hopper model's pool).
      generation_rate_per_s: hopper parcels generated per second while filling.
      conversion_z_m: a hopper parcel whose centre is below this has left the outlet.
      floor_z_m: top of the floor.
      top_z_m: top of the walls.
    """

    fine_per_parcel: int
    parcel_mass_kg: float
    parcel_diameter_m: float
    unit_parcel_mass_kg: float
    generated: int
    generation_rate_per_s: float
    conversion_z_m: float
    floor_z_m: float
    top_z_m: float

    @property
    def rows(self) -> int:
        """Unit parcels (event rows) the whole fill stands for."""
        return self.generated * self.fine_per_parcel


def _check_slots(h: Hopper) -> None:
    """The outlet slots fit the floor without merging: offset 0 (one central slot) or in
    [outlet_width_m/2, (width_m - outlet_width_m)/2]."""
    apart = Bounds(h.outlet_width_m / 2, (h.width_m - h.outlet_width_m) / 2,
                   lo_name="outlet_width_m/2", hi_name="(width_m - outlet_width_m)/2")
    outer = h.outlet_offset_m + h.outlet_width_m / 2
    if outer > h.width_m / 2 + 1e-12 or 0 < h.outlet_offset_m < h.outlet_width_m / 2:
        raise out_of_range("hopper.outlet_offset_m", h.outlet_offset_m, f"0 or {apart.text()}")


def check_hopper(config: Config) -> None:
    """Cross-field rules of the hopper parameters (raises :class:`ParameterError`)."""
    h = config.hopper
    opening = field_bounds(Hopper, "baffle_opening_m").replace(hi=h.depth_m, hi_inclusive=True, hi_name="depth_m")
    if not opening.replace(hi=h.depth_m + 1e-12).contains(h.baffle_opening_m):
        raise out_of_range("hopper.baffle_opening_m", h.baffle_opening_m, opening.text())
    settle = Bounds(2 * h.timestep_s, math.inf, hi_inclusive=False, lo_name="2 * hopper.timestep_s")
    if not settle.contains(h.contact_timeconst_s):
        raise out_of_range("hopper.contact_timeconst_s", h.contact_timeconst_s, settle.text())
    _check_slots(h)
    d = hopper_layout(config).parcel_diameter_m
    if d >= min(h.outlet_width_m, h.baffle_opening_m, h.width_m, h.depth_m):
        raise ParameterError(f"hopper.parcel_diameter_m = {h.parcel_diameter_m} (rounded to {d:.4f} m) "
                             f"does not pass the outlet ({h.outlet_width_m} x {h.baffle_opening_m} m); "
                             f"lower it or raise feed.parcels_per_second")


def hopper_layout(config: Config) -> HopperLayout:
    """The :class:`HopperLayout` of ``config``."""
    h, m = config.hopper, config.material
    unit = parcel_mass_kg(config)
    sphere = sphere_mass_kg(h.parcel_diameter_m, m.particle_density_kgpm3)
    k = max(1, int(round(float(sphere) / unit)))
    mass = k * unit
    diameter = (6 * mass / (math.pi * m.particle_density_kgpm3)) ** (1 / 3)
    rate = config.feed.feed_rate_kgps / mass
    fill = min(h.fill_time_s, config.run.duration_s)
    generated = int(math.ceil(fill * rate - 1e-9)) if fill > 0 else 0
    floor = h.outlet_height_m
    baffle_bottom = floor - 4 * h.wall_thickness_m
    largest = max(config.material.size_classes_mm) / 2000
    return HopperLayout(fine_per_parcel=k, parcel_mass_kg=mass, parcel_diameter_m=diameter,
                        unit_parcel_mass_kg=unit, generated=generated, generation_rate_per_s=rate,
                        conversion_z_m=baffle_bottom - max(diameter / 2, largest) - 0.002,
                        floor_z_m=floor, top_z_m=floor + h.height_m)


def slot_count(config: Config) -> int:
    return 2 if config.hopper.outlet_offset_m > 0 else 1


def expected_outlet_flow_kgps(config: Config) -> float:
    """Rough discharge of the open slots by Beverloo's law (for sizing pools, not a result).

    W = C ρ_b √g (L − k d)(B − k d)^{3/2} per slot, with the open length L
    (``baffle_opening_m``), the slot width B, ρ_b = 0.6 ρ_p and the hopper
    parcel's diameter d. The measured flow is in ``feed_measured.json``.
    """
    h = config.hopper
    d = hopper_layout(config).parcel_diameter_m
    rho_b = BULK_PACKING * config.material.particle_density_kgpm3
    length = max(h.baffle_opening_m - BEVERLOO_K * d, 0.0)
    width = max(h.outlet_width_m - BEVERLOO_K * d, 0.0)
    per_slot = BEVERLOO_C * rho_b * math.sqrt(config.material.gravity_mps2) * length * width ** 1.5
    return slot_count(config) * per_slot


def unit_pool_demand(config: Config, residence_s: float) -> tuple[float, float]:
    """(parcels per second per disc, residence) for the full scene's pool of unit parcels.

    The outlet may pass more than the nominal feed (the larger of
    ``feed.feed_rate_kgps`` and 1.2x :func:`expected_outlet_flow_kgps`
    counts), and parcels enter MuJoCo a little before the unit
    (``sim.hopper.INSERT_MARGIN_M``), so they stay 0.05 s longer than an inlet's.
    A class of the pool that runs dry is regrown and the run restarted (``sim.simulation.simulate``).
    """
    rate_kgps = max(config.feed.feed_rate_kgps, 1.2 * expected_outlet_flow_kgps(config))
    return rate_kgps / 2 / parcel_mass_kg(config), residence_s + 0.05


def hopper_contact(config: Config) -> dict:
    """solref/solimp of the pile's contacts: soft, critically damped."""
    return dict(solref=[config.hopper.contact_timeconst_s, 1.0], solimp=[0.9, 0.95, 0.001, 0.5, 2.0])


ARENA_BYTES_PER_BODY_PAIR = 20
"""The hopper model's arena (MuJoCo's ``size memory``), per pair of its bodies. The pile's peak
use grows with the square of its bodies (the broad-phase's buffers): 61.6 MiB at most for the
study's pile of 4003 bodies filling and draining (4.03 bytes a body pair), 22.3 MiB for 2403
(4.05), so 20 leaves a margin of about 5 (4.96). Left to MuJoCo (``memory`` -1), the study's pile reserved
22.6 GiB: a machine with less memory than that cannot even build it."""
ARENA_MIN_BYTES = 64 << 20
"""Least arena of the hopper model (small piles)."""


def hopper_arena_bytes(n_bodies: int) -> int:
    """Arena (bytes) the hopper model of ``n_bodies`` bodies is compiled with (:data:`ARENA_BYTES_PER_BODY_PAIR`)."""
    return max(ARENA_MIN_BYTES, ARENA_BYTES_PER_BODY_PAIR * n_bodies * n_bodies)


def build_hopper_spec(config: Config) -> tuple[mujoco.MjSpec, HopperLayout]:
    """MjSpec of the hopper model: the full scene's hopper and one body per hopper parcel."""
    check_hopper(config)
    lay = hopper_layout(config)
    h, m, c = config.hopper, config.material, config.contact
    spec = mujoco.MjSpec()
    spec.modelname = "spreader_hopper"
    o = spec.option
    o.timestep = h.timestep_s
    o.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    o.solver = mujoco.mjtSolver.mjSOL_CG
    o.iterations = 100
    o.tolerance = h.solver_tolerance
    o.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    o.gravity = [0.0, 0.0, -m.gravity_mps2]
    o.sleep_tolerance = max(h.sleep_tolerance_mps, 1e-9)
    o.enableflags = int(mujoco.mjtEnableBit.mjENBL_SLEEP) if h.sleep_tolerance_mps > 0 else 0
    add_hopper(spec, config)
    contact = hopper_contact(config)
    for geom in spec.geoms:
        geom.solref, geom.solimp = contact["solref"], contact["solimp"]
        if h.conveyor_speed_mps > 0 and geom.name.startswith(("hopper_floor", "baffle_plate")):
            geom.friction = [0.0, 0.0, 0.0]  # the belt's friction replaces the floor's
    # The baffle carries the pile; let it sleep with it (its servo is woken by hand).
    spec.body("baffle").sleep = mujoco.mjtSleepPolicy.mjSLEEP_ALLOWED
    n = lay.generated
    for i in range(n):
        body = spec.worldbody.add_body(name=f"hopper_parcel_{i}", gravcomp=1.0,
                                       pos=[i * PARK_SPACING_M - n * PARK_SPACING_M / 2, -5.0, PARK_HEIGHT_M],
                                       sleep=mujoco.mjtSleepPolicy.mjSLEEP_INIT)
        body.add_freejoint()
        geom = body.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[lay.parcel_diameter_m / 2, 0, 0],
                             mass=lay.parcel_mass_kg, friction=[c.particle_friction, 0.005, 0.0001],
                             rgba=(0.6, 0.45, 0.25, 1.0), **contact)
        geom.contype, geom.conaffinity = 1, 3  # each other (bit 0) and the steel (bit 1)
    spec.memory = hopper_arena_bytes(len(spec.bodies))
    return spec, lay


def build_hopper_model(config: Config) -> tuple[mujoco.MjModel, HopperLayout]:
    """Compiled hopper model and its layout."""
    spec, lay = build_hopper_spec(config)
    return spec.compile(), lay


def add_hopper(spec: mujoco.MjSpec, config: Config) -> None:
    """Hopper over the gap between the discs, its outlet slots and the feed baffle.

    The hopper is a box of ``width`` (x) × ``depth`` (y) × ``height`` whose
    floor has two slots ``outlet_width`` wide (x), centred ``outlet_offset``
    either side of the central plane over the discs' faces (one central slot
    over the gap when the offset is 0); the baffle is a plate under the slots
    that slides along +y on ``baffle_slide`` to open them.
    """
    h = config.hopper
    _check_slots(h)
    t = h.wall_thickness_m
    body = spec.worldbody.add_body(name="hopper", pos=[0, 0, h.outlet_height_m])
    wx, wy, hz = h.width_m / 2, h.depth_m / 2, h.height_m / 2
    outer = h.outlet_offset_m + h.outlet_width_m / 2   # slots span |x| in [offset - w/2, outer]
    inner = h.outlet_offset_m - h.outlet_width_m / 2
    steel_box(body, "hopper_wall_px", (wx + t, 0, hz), (t, wy + 2 * t, hz), config)
    steel_box(body, "hopper_wall_nx", (-wx - t, 0, hz), (t, wy + 2 * t, hz), config)
    steel_box(body, "hopper_wall_py", (0, wy + t, hz), (wx, t, hz), config)
    steel_box(body, "hopper_wall_ny", (0, -wy - t, hz), (wx, t, hz), config)
    floor_half = (wx - outer) / 2
    if floor_half > 1e-9:
        for sign, tag in ((1, "px"), (-1, "nx")):
            steel_box(body, f"hopper_floor_{tag}", (sign * (outer + floor_half), 0, -t), (floor_half, wy, t), config)
    if h.outlet_offset_m > 0 and inner > 1e-9:
        steel_box(body, "hopper_floor_mid", (0, 0, -t), (inner, wy, t), config)
    baffle = body.add_body(name="baffle", pos=[0, 0, -3 * t])
    baffle.add_joint(name="baffle_slide", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0, 1, 0],
                     range=[0, h.depth_m + 0.02])
    steel_box(baffle, "baffle_plate", (0, 0, 0), (outer + t, wy, t), config)
    act = spec.add_actuator(name="baffle_motor", target="baffle_slide", trntype=mujoco.mjtTrn.mjTRN_JOINT)
    act.set_to_position(kp=2000.0, kv=200.0)
    # The baffle plate is thin and light; give it a real mass so the pile's
    # weight does not make the position servo sag.
    baffle.first_geom().density = config.material.steel_density_kgpm3
