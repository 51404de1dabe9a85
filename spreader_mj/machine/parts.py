"""Small parts every model shares: contact bits, parking slots, colours, contact settings, steel boxes.

Contact design (measurements in ``docs/contact_calibration.md``): every
contact uses a one-step damper for its normal direction, ``solref = (0,
-(1+e)/dt)``, which gives restitution ``e`` at any impact speed for the step it
was computed with. Particle–steel contacts are explicit ``<pair>`` elements
because only pairs carry ``solreffriction``; particle–particle and
particle–soil contacts are ordinary geom collisions selected by
contype/conaffinity, with ``priority`` giving the ground its own soil values.
"""

from __future__ import annotations

import mujoco

from spreader_mj.config.params import Config

# contype/conaffinity bits: particles collide with each other through bit 0
# and with the ground and hopper through bit 1; steel parts of the throwing
# unit collide only through explicit pairs.
BIT_PARTICLE = 1
BIT_STATIC = 2


PARK_HEIGHT_M = 50.0
"""Height of the pool's parking slots, far from everything that collides."""
PARK_SPACING_M = 0.1


STEEL_RGBA = (0.55, 0.57, 0.6, 1.0)
BLADE_RGBA = (0.85, 0.35, 0.15, 1.0)
GROUND_RGBA = (0.45, 0.38, 0.3, 1.0)
CLASS_RGBA = ((0.95, 0.9, 0.3, 1), (0.3, 0.8, 0.3, 1), (0.2, 0.6, 0.95, 1),
              (0.7, 0.3, 0.9, 1), (0.95, 0.25, 0.25, 1))


def one_step_damper(restitution: float, timestep_s: float, recovery_timeconst_s: float = 0.0) -> list[float]:
    """Direct ``solref`` (-stiffness, -damping) that reverses the approach speed to ``-e·v`` in one step.

    The damper alone has no stiffness, so an overlap, once made, never
    recovers and grows under sustained load (a small sphere squeezed between a
    blade and a large one); a weak stiffness ``1/T²`` with ``T =
    recovery_timeconst_s`` (≫ dt) pushes it out over ``T`` while adding only
    ``depth·dt/T²`` of speed per step to an impact.
    """
    stiffness = 1.0 / recovery_timeconst_s ** 2 if recovery_timeconst_s > 0 else 0.0
    return [-stiffness, -(1.0 + restitution) / timestep_s]


def steel_solimp(config: Config) -> list[float]:
    """solimp of steel (beyond its soft layer) and soil contacts."""
    c = config.contact
    return [c.impedance, c.impedance, c.solimp_width_m, 0.5, 2.0]


def rolling_settings(rolling_friction: float, radius_m: float) -> tuple[int, float, float]:
    """(condim, torsional, rolling coefficient in metres) of a contact with DEM rolling friction μ_r.

    The DEM's μ_r is dimensionless (torque ≤ μ_r·R·N); MuJoCo's coefficients
    are lengths (torque ≤ coefficient·N), so a sphere of radius ``radius_m``
    gets μ_r·R. The torsional coefficient gets the same: EDEM's rolling
    torque opposes the sphere's whole angular velocity, its spin about the
    normal included, and MuJoCo has rolling friction only together with
    torsional friction (condim 6). With μ_r = 0 the contact stays condim 3,
    where MuJoCo ignores both; they keep the values the model always had, so
    such a model compiles bit for bit as before.
    """
    if rolling_friction > 0:
        k = rolling_friction * radius_m
        return 6, k, k
    return 3, 0.005, 0.0001


def steel_pair_settings(config: Config, *, radius_m: float) -> dict:
    """Keyword arguments of ``MjSpec.add_pair`` for a particle–steel contact of a sphere of ``radius_m``."""
    c = config.contact
    condim, spin, roll = rolling_settings(c.steel_rolling_friction, radius_m)
    return dict(condim=condim, friction=[c.steel_friction, c.steel_friction, spin, roll, roll],
                solref=one_step_damper(c.steel_restitution, config.solver.timestep_s, c.recovery_timeconst_s),
                solimp=[c.steel_layer_impedance, c.impedance, c.steel_layer_width_m, 0.5, 2.0],
                solreffriction=[c.friction_timeconst_s, 1.0])


def ground_bit(config: Config, size_class: int) -> int:
    """The conaffinity bit through which a particle of ``size_class`` touches the ground.

    Without soil rolling friction there is one ground plane, touched through
    :data:`BIT_STATIC` like the hopper. With it the ground is one plane per
    size class (:func:`~spreader_mj.machine.model.add_ground`), each touched
    only through its class's own bit, because the ground's higher priority
    makes its friction govern the contact and the rolling coefficient μ_r·R
    differs per radius.
    """
    if config.contact.soil_rolling_friction > 0:  # params.MAX_SOIL_ROLLING_CLASSES: bits 2…31
        return 1 << (2 + size_class)
    return BIT_STATIC


def particle_geom_settings(config: Config, *, radius_m: float) -> dict:
    """Contact keyword arguments of a particle's sphere geom of ``radius_m`` (particle–particle values).

    Between two particles MuJoCo takes the element-wise largest friction of
    the two geoms: two spheres get the larger one's μ_r·R, which is the DEM
    torque for equal spheres and overstates it on the smaller of unequal ones.

    Air drag is not MuJoCo's fluid model: its ellipsoid model adds a force
    ∝ ω × v on a spinning sphere even with Magnus lift off (measured: a
    1.25 mm sphere at 300 rad/s drifted 7 cm sideways in 0.3 s), and particles
    leave the blades spinning fast. The stepping core applies the flight
    model's drag to particles inside MuJoCo instead.
    """
    c = config.contact
    condim, spin, roll = rolling_settings(c.particle_rolling_friction, radius_m)
    return dict(condim=condim, friction=[c.particle_friction, spin, roll],
                solref=one_step_damper(c.particle_restitution, config.solver.timestep_s, c.recovery_timeconst_s),
                solimp=[c.particle_impedance, c.particle_impedance, c.solimp_width_m, 0.5, 2.0])


def static_steel(geom, config: Config) -> None:
    """Steel that collides with particles as an ordinary (priority) geom."""
    c = config.contact
    geom.contype, geom.conaffinity, geom.priority = BIT_STATIC, 0, 1
    geom.friction = [c.steel_friction, 0.005, 0.0001]
    geom.solref = one_step_damper(c.steel_restitution, config.solver.timestep_s, c.recovery_timeconst_s)
    geom.solimp = steel_solimp(config)
    geom.rgba = STEEL_RGBA


def steel_box(body, name, centre, half, config: Config):
    """A static steel box geom on ``body``: ``centre`` and half sizes ``half`` in metres."""
    geom = body.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_BOX, size=list(half), pos=list(centre))
    static_steel(geom, config)
    return geom
