"""Small probe scenes that measure the contact model the spreader uses.

Every probe is built with :class:`mujoco.MjSpec` from the *same* settings as the
real model: the scene options come from ``model._set_options``, a particle–steel
contact is an explicit pair made with :func:`parts.steel_pair_settings`, a
particle's sphere geom carries :func:`parts.particle_geom_settings`, and the soil
is the model's own ground plane (``model._add_ground``). The probes are

* a steel plate (a box 4 mm thick, top face at z = 0) and one free sphere;
* two free spheres (particle–particle, an ordinary geom collision);
* the soil plane and one free sphere.

Impacts are run with gravity off, so that the velocities just before and just
after the contact are the impact's alone; the sliding probe keeps gravity. Air
is off in every probe (``option.density = 0``): drag would decelerate a sliding
3.75 mm sphere at 5 m/s three times harder than its friction.

Options that the :class:`~spreader_mj.config.params.Config` does not hold (``impratio``,
``noslip_iterations``, a pair's ``condim`` …) can be tried through ``options``
(attributes of ``spec.option``) and ``pair_overrides`` (keyword arguments of
``add_pair`` replacing the model's); they exist for the calibration sweep in
``tools/calibrate_contact.py`` and are not part of the model.
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Any, Mapping

import mujoco
import numpy as np

from spreader_mj.machine.model import add_ground, set_options
from spreader_mj.machine import parts
from spreader_mj.config.params import Config

PLATE_THICKNESS_M = 0.004
"""Thickness of the steel probe plate (the blades' assumed 4 mm)."""
PLATE_HALF_LENGTH_M = 6.0
"""Long enough for a sphere to slide at 15 m/s for a quarter of a second."""

PAIRS = ("steel", "particle", "soil")


# --------------------------------------------------------------------------- scenes

def _spec(config: Config, options: Mapping[str, Any] | None) -> mujoco.MjSpec:
    spec = mujoco.MjSpec()
    spec.modelname = "contact_probe"
    set_options(spec, config)
    # A probe sphere must not fall asleep between set-up and measurement, and
    # the probes measure the contact alone: no air (the model may give the
    # particle geoms a fluid model).
    spec.option.enableflags &= ~int(mujoco.mjtEnableBit.mjENBL_SLEEP)
    spec.option.density = 0.0
    spec.option.viscosity = 0.0
    for name, value in (options or {}).items():
        if not hasattr(spec.option, name):
            raise AttributeError(f"mjOption has no attribute {name!r}")
        setattr(spec.option, name, value)
    return spec


def _add_sphere(spec: mujoco.MjSpec, config: Config, name: str, diameter_m: float, pos) -> None:
    """A free particle exactly like a pool particle (geom settings and collision bits)."""
    body = spec.worldbody.add_body(name=name, pos=list(pos))
    body.add_freejoint(name=name)
    geom = body.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[diameter_m / 2, 0, 0],
                         density=config.material.particle_density_kgpm3,
                         **parts.particle_geom_settings(config, radius_m=diameter_m / 2))
    pp = parts.BIT_PARTICLE if config.contact.particle_collisions else 0
    geom.contype = pp
    geom.conaffinity = pp | parts.BIT_STATIC | parts.ground_bit(config, 0)


def _add_plate(spec: mujoco.MjSpec, config: Config, sphere_names, pair_overrides, *, diameter_m: float) -> None:
    """A steel plate, top face at z = 0, touching particles (of ``diameter_m``) only through pairs (like a blade)."""
    plate = spec.worldbody.add_geom(
        name="plate", type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[PLATE_HALF_LENGTH_M, 0.5, PLATE_THICKNESS_M / 2], pos=[0, 0, -PLATE_THICKNESS_M / 2])
    plate.contype = plate.conaffinity = 0
    kwargs = dict(parts.steel_pair_settings(config, radius_m=diameter_m / 2))
    kwargs.update(pair_overrides or {})
    for name in sphere_names:
        spec.add_pair(geomname1="plate", geomname2=name, **kwargs)


def _add_particle_slab(spec: mujoco.MjSpec, config: Config, diameter_m: float) -> None:
    """A fixed slab of particle material (a particle's geom settings for ``diameter_m``), top face at z = 0.

    A sphere on it meets the values MuJoCo combines for two particles of that
    size: an ordinary geom collision of equal priority.
    """
    slab = spec.worldbody.add_geom(
        name="slab", type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[PLATE_HALF_LENGTH_M, 0.5, PLATE_THICKNESS_M / 2], pos=[0, 0, -PLATE_THICKNESS_M / 2],
        **parts.particle_geom_settings(config, radius_m=diameter_m / 2))
    slab.contype = slab.conaffinity = parts.BIT_PARTICLE


def pair_coefficients(config: Config, pair: str) -> tuple[float, float, float]:
    """(friction μ, restitution e, rolling friction μ_r) of contact ``pair`` (steel, particle or soil)."""
    c = config.contact
    return {"steel": (c.steel_friction, c.steel_restitution, c.steel_rolling_friction),
            "particle": (c.particle_friction, c.particle_restitution, c.particle_rolling_friction),
            "soil": (c.soil_friction, c.soil_restitution, c.soil_rolling_friction)}[pair]


def _soil_level(config: Config) -> float:
    return -config.geometry.disc_height_m


def _compile(spec: mujoco.MjSpec) -> tuple[mujoco.MjModel, mujoco.MjData]:
    m = spec.compile()
    return m, mujoco.MjData(m)


def _no_gravity(config: Config) -> Config:
    return config.replace(material={"gravity_mps2": 0.0})


def _surface_scene(config: Config, pair: str, diameter_m: float, start_gap_m: float, *,
                   options=None, pair_overrides=None):
    """Plate or soil with one sphere whose bottom is ``start_gap_m`` above the surface."""
    spec = _spec(config, options)
    r = diameter_m / 2
    if pair == "steel":
        level = 0.0
        _add_sphere(spec, config, "p0", diameter_m, (0, 0, level + r + start_gap_m))
        _add_plate(spec, config, ["p0"], pair_overrides, diameter_m=diameter_m)
    elif pair == "soil":
        level = _soil_level(config)
        # The probe sphere is the one size class, so the ground's class-0 plane is its own.
        config = config.replace(material={"size_classes_mm": (diameter_m * 1000,), "mass_fractions": (1.0,)},
                                feed={"landings_file": ""})  # no inlet here; a landing set holds other sizes
        add_ground(spec, config)
        _add_sphere(spec, config, "p0", diameter_m, (0, 0, level + r + start_gap_m))
    elif pair == "particle":
        level = 0.0
        _add_sphere(spec, config, "p0", diameter_m, (0, 0, level + r + start_gap_m))
        _add_particle_slab(spec, config, diameter_m)
    else:
        raise ValueError(f"pair = {pair!r}; allowed here: {', '.join(PAIRS)}")
    m, d = _compile(spec)
    return m, d, level


# --------------------------------------------------------------------------- impacts

@dataclasses.dataclass(frozen=True)
class Impact:
    """What one impact did.

    ``restitution`` is −v_n(after)/v_n(before) along the surface normal (for
    two spheres, of the relative velocity); a negative value means the sphere
    went through. ``tangential_ratio`` is the centre's tangential velocity after
    over before; ``slip_ratio`` the same for the contact point's velocity
    (centre + ω × r) — both only for oblique impacts. ``max_penetration_m`` is the
    deepest geometric overlap seen, ``contact_steps`` how many steps had a
    contact, ``reported_depth_m`` the deepest overlap MuJoCo reported
    (−``mjContact.dist``; a speculative contact reports a synthetic one).
    """

    restitution: float
    tangential_ratio: float = math.nan
    slip_ratio: float = math.nan
    spin_radps: float = math.nan
    max_penetration_m: float = 0.0
    contact_steps: int = 0
    reported_depth_m: float = 0.0


def _run_impact(m, d, normal_of, depth_of, *, max_steps: int):
    """Step until a contact has come and gone; returns (steps with a contact, deepest overlap, deepest reported).

    The overlap is geometric (``depth_of``), not ``mjContact.dist``: a
    speculative contact carries a synthetic distance (−solimp width when the
    contact has no stiffness) long before the geoms touch.
    """
    touched, free_after, steps_in, depth, reported = False, 0, 0, 0.0, 0.0
    for _ in range(max_steps):
        mujoco.mj_step(m, d)
        depth = max(depth, float(depth_of(d)))
        if d.ncon:
            reported = max(reported, float(-d.contact.dist[:d.ncon].min()))
            touched = True
            free_after = 0
            steps_in += 1
        elif touched:
            free_after += 1
            if free_after >= 3 and normal_of(d) > 0:
                break
    return steps_in, depth, reported


def measure_normal_restitution(config: Config, *, pair: str = "steel", speed_mps: float,
                               diameter_m: float = 0.00375, phase: float = 0.5,
                               options: Mapping[str, Any] | None = None,
                               pair_overrides: Mapping[str, Any] | None = None) -> Impact:
    """Normal restitution of a head-on impact at ``speed_mps`` (gravity off).

    ``pair``: ``"steel"`` (sphere on the 4 mm plate), ``"particle"`` (two equal
    spheres meeting at a relative speed ``speed_mps``) or ``"soil"`` (sphere on the
    ground plane). ``phase`` (0..1) sets where within a step the first contact
    falls: the sphere starts ``(1 + phase)`` steps of travel away.
    """
    config = _no_gravity(config)
    dt = config.solver.timestep_s
    gap = (1.0 + phase) * speed_mps * dt
    max_steps = 200 + int(10 * gap / max(speed_mps * dt, 1e-12))
    if pair == "particle":
        spec = _spec(config, options)
        r = diameter_m / 2
        half = r + gap / 2
        _add_sphere(spec, config, "p0", diameter_m, (-half, 0, 0))
        _add_sphere(spec, config, "p1", diameter_m, (half, 0, 0))
        m, d = _compile(spec)
        d.qvel[0] = speed_mps / 2
        d.qvel[6] = -speed_mps / 2
        steps, depth, reported = _run_impact(m, d, lambda d: d.qvel[6] - d.qvel[0],
                                             lambda d: diameter_m - abs(d.qpos[7] - d.qpos[0]), max_steps=max_steps)
        e = (d.qvel[6] - d.qvel[0]) / speed_mps
        return Impact(restitution=float(e), max_penetration_m=depth, contact_steps=steps, reported_depth_m=reported)
    m, d, level = _surface_scene(config, pair, diameter_m, gap, options=options, pair_overrides=pair_overrides)
    d.qvel[2] = -speed_mps
    steps, depth, reported = _run_impact(m, d, lambda d: d.qvel[2], lambda d: level + diameter_m / 2 - d.qpos[2],
                                         max_steps=max_steps)
    return Impact(restitution=float(d.qvel[2] / speed_mps), max_penetration_m=depth, contact_steps=steps,
                  reported_depth_m=reported)


def oblique_theory(config: Config, *, angle_deg: float = 45.0, pair: str = "steel") -> dict[str, float]:
    """Coulomb impulse theory for a solid sphere, without spin, hitting a surface.

    ``angle_deg`` is measured from the surface normal. While the contact point
    slides throughout the impact, the tangential impulse is μ(1+e)·m·v_n, so the
    centre keeps ``1 − μ(1+e)·v_n/v_t`` of its tangential velocity and the contact
    point (centre + ω × r, with I = 2/5 m r²) keeps ``1 − 3.5·μ(1+e)·v_n/v_t``; if
    that would reverse the slip the sphere leaves rolling, the centre keeping 5/7.
    """
    mu, e, _ = pair_coefficients(config, pair)
    a = math.radians(angle_deg)
    k = mu * (1 + e) * math.cos(a) / math.sin(a)
    if 3.5 * k < 1.0:
        return dict(tangential_ratio=1 - k, slip_ratio=1 - 3.5 * k, restitution=e, sliding=True)
    return dict(tangential_ratio=5 / 7, slip_ratio=0.0, restitution=e, sliding=False)


def measure_oblique_impact(config: Config, *, speed_mps: float, angle_deg: float = 45.0,
                           diameter_m: float = 0.00375, pair: str = "steel", phase: float = 0.5,
                           options: Mapping[str, Any] | None = None,
                           pair_overrides: Mapping[str, Any] | None = None) -> Impact:
    """An impact at ``speed_mps``, ``angle_deg`` from the normal, of a non-spinning sphere (gravity off).

    Returns the normal restitution and the centre's tangential velocity ratio
    (compare :func:`oblique_theory` ``tangential_ratio``: 1 − μ(1+e) = 0.824 at
    45° for μ = 0.11, e = 0.6) and the contact point's (``slip_ratio``).
    """
    config = _no_gravity(config)
    dt = config.solver.timestep_s
    a = math.radians(angle_deg)
    vn, vt = speed_mps * math.cos(a), speed_mps * math.sin(a)
    gap = (1.0 + phase) * vn * dt
    m, d, level = _surface_scene(config, pair, diameter_m, gap, options=options, pair_overrides=pair_overrides)
    d.qvel[0], d.qvel[2] = vt, -vn
    steps, depth, reported = _run_impact(m, d, lambda d: d.qvel[2], lambda d: level + diameter_m / 2 - d.qpos[2],
                                         max_steps=200)
    r = diameter_m / 2
    # contact point at -r·z: v_point = v + ω × (−r ẑ); its x component is v_x − r·ω_y
    slip = d.qvel[0] - r * d.qvel[4]
    return Impact(restitution=float(d.qvel[2] / vn), tangential_ratio=float(d.qvel[0] / vt),
                  slip_ratio=float(slip / vt), spin_radps=float(d.qvel[4]),
                  max_penetration_m=depth, contact_steps=steps, reported_depth_m=reported)


def rebound_error(config: Config, *, angle_deg: float, speed_mps: float = 10.0,
                  diameter_m: float = 0.00375, pair: str = "steel",
                  options: Mapping[str, Any] | None = None,
                  pair_overrides: Mapping[str, Any] | None = None) -> float:
    """|v_out − v_out(theory)| / |v_in| of an oblique impact: the error of the rebound velocity.

    The theory is :func:`oblique_theory` (normal ``e·v_n``, tangential the Coulomb
    value); one number for the normal and the tangential error together.
    """
    imp = measure_oblique_impact(config, speed_mps=speed_mps, angle_deg=angle_deg, diameter_m=diameter_m,
                                 pair=pair, options=options, pair_overrides=pair_overrides)
    th = oblique_theory(config, angle_deg=angle_deg, pair=pair)
    a = math.radians(angle_deg)
    return math.hypot((imp.tangential_ratio - th["tangential_ratio"]) * math.sin(a),
                      (imp.restitution - th["restitution"]) * math.cos(a))


# --------------------------------------------------------------------------- sliding

@dataclasses.dataclass(frozen=True)
class Slide:
    """A sphere sliding on a flat surface under gravity.

    ``deceleration_ratio``: mean deceleration of the centre over the window,
    over μg (1 while the contact slides and stays closed; the time spent
    airborne lowers it). ``hop_mm``: the highest the sphere's bottom rose above
    its starting height. ``contact_fraction``: share of steps with a contact.
    ``window_s``: the measuring window, shorter than the time to roll.
    ``first_hop_mm``: the apex of the first flight. Each landing rebounds with
    the restitution and the contact adds the same lift again, so later hops
    grow toward (first lift speed / (1 − e))²/2g; ``hop_mm`` is the highest in
    the window.
    """

    deceleration_ratio: float
    hop_mm: float
    contact_fraction: float
    window_s: float
    first_hop_mm: float = 0.0

    def __iter__(self):  # (deceleration_ratio, hop_mm) = measure_slide(...)
        return iter((self.deceleration_ratio, self.hop_mm))


def slide_window_s(config: Config, speed_mps: float, *, pair: str = "steel",
                   load_mps2: float | None = None) -> float:
    """Measuring window: half the time a sphere needs to start rolling, v/(3.5·μ·a)/2.

    ``a`` is the pressing acceleration (gravity unless ``load_mps2``). Capped so
    that the sphere stays on the probe plate.
    """
    mu = pair_coefficients(config, pair)[0]
    load = config.material.gravity_mps2 if load_mps2 is None else load_mps2
    t_roll = speed_mps / (3.5 * mu * load)
    return min(0.5 * t_roll, 1.5 * PLATE_HALF_LENGTH_M / max(speed_mps, 1e-9))


def measure_slide(config: Config, *, speed_mps: float, diameter_m: float = 0.00375,
                  pair: str = "steel", window_s: float | None = None, load_mps2: float | None = None,
                  options: Mapping[str, Any] | None = None,
                  pair_overrides: Mapping[str, Any] | None = None) -> Slide:
    """A sphere resting on the plate is given ``speed_mps`` along it, without spin.

    Returns a :class:`Slide`; it unpacks as ``(deceleration_ratio, hop_mm)``.
    The deceleration is the least-squares slope of the centre's velocity along
    the plate over the window (:func:`slide_window_s`: the contact point slides
    throughout it), over μ·a with a = g. ``load_mps2`` presses the sphere on
    with ``a = load_mps2`` instead (gravity plus a constant applied force), as
    the Coriolis and centripetal loads press a particle on a spinning blade.
    The sphere starts 1 µm into the plate, so its contact is active from the
    first step (it does not fall onto the plate).
    """
    dt = config.solver.timestep_s
    g = config.material.gravity_mps2
    load = g if load_mps2 is None else load_mps2
    window = window_s if window_s is not None else slide_window_s(config, speed_mps, pair=pair, load_mps2=load)
    m, d, level = _surface_scene(config, pair, diameter_m, -1e-6, options=options, pair_overrides=pair_overrides)
    d.qpos[0] = -PLATE_HALF_LENGTH_M + 0.05 if pair == "steel" else 0.0
    d.qvel[0] = speed_mps
    d.xfrc_applied[1, 2] = -m.body_mass[1] * (load - g)
    z0 = d.qpos[2]
    n = max(2, int(round(window / dt)))
    vx = np.empty(n)
    top, touching = z0, 0
    flying, first = False, None
    for i in range(n):
        mujoco.mj_step(m, d)
        vx[i] = d.qvel[0]
        top = max(top, d.qpos[2])
        touching += d.ncon > 0
        if first is None:
            if d.ncon == 0:
                flying = True
            elif flying:
                first = top
    t = (np.arange(n) + 1) * dt
    slope = np.polyfit(t, vx, 1)[0]
    mu = pair_coefficients(config, pair)[0]
    return Slide(deceleration_ratio=float(-slope / (mu * load)),
                 hop_mm=float((top - z0) * 1000), contact_fraction=touching / n, window_s=n * dt,
                 first_hop_mm=float(((top if first is None else first) - z0) * 1000))


# --------------------------------------------------------------------------- rolling

@dataclasses.dataclass(frozen=True)
class RollingTheory:
    """A solid sphere with rolling friction μ_r (torque ≤ μ_r·R·N) on a flat surface of friction μ.

    ``deceleration_dem_mps2``: rolling without slip on a level surface, the
    DEM's independent rolling limit: a = (5/7)·μ_r·g. ``onset_dem_deg``: the
    incline at which a sphere at rest starts to move, tan θ = min(μ_r, μ).

    ``deceleration_mps2``, ``onset_deg``: the same for MuJoCo's contact model,
    whose friction cone bounds the tangential force F, the torsional and the
    rolling torques M *together*. At rest on an incline F = m·g·sin θ and
    M = F·R; rolling on the level F = (5/7)·M/R. With the elliptic cone
    (F/μN)² + (M/(μ_r·R·N))² ≤ 1, so

    * tan θ = 1 / sqrt(1/μ² + 1/μ_r²),
    * a = (5/7)·μ_r·g / sqrt(1 + (5μ_r / 7μ)²);

    with the pyramidal cone |F|/μN + |M|/(μ_r·R·N) ≤ 1, so
    tan θ = 1 / (1/μ + 1/μ_r) and a = (5/7)·μ_r·g / (1 + 5μ_r / 7μ).
    Both assume the sphere rolls without slip (5μ_r < 7μ). Neither depends
    on R: MuJoCo's coefficient is μ_r·R.
    """

    deceleration_dem_mps2: float
    deceleration_mps2: float
    onset_dem_deg: float
    onset_deg: float


def rolling_theory(config: Config, *, pair: str = "steel") -> RollingTheory:
    """:class:`RollingTheory` of ``pair`` with ``config``'s μ, μ_r, cone and gravity."""
    mu, _, mu_r = pair_coefficients(config, pair)
    if mu_r <= 0 or mu <= 0:
        raise ValueError(f"contact.{pair}_rolling_friction = {mu_r:g}, contact.{pair}_friction = {mu:g}: "
                         f"the rolling sphere needs both > 0")
    g = config.material.gravity_mps2
    k = 5 * mu_r / (7 * mu)
    if config.contact.cone == "elliptic":
        share, onset = 1 / math.hypot(1, k), 1 / math.hypot(1 / mu, 1 / mu_r)
    else:
        share, onset = 1 / (1 + k), 1 / (1 / mu + 1 / mu_r)
    return RollingTheory(deceleration_dem_mps2=5 / 7 * mu_r * g, deceleration_mps2=5 / 7 * mu_r * g * share,
                         onset_dem_deg=math.degrees(math.atan(min(mu_r, mu))),
                         onset_deg=math.degrees(math.atan(onset)))


@dataclasses.dataclass(frozen=True)
class Rolling:
    """A sphere rolling on a level surface under gravity.

    ``deceleration_mps2``: least-squares slope of the centre's velocity over
    the window (half the time to stop by the theory), negated.
    ``max_slip_mps``: the largest speed of the contact point (centre + ω × r)
    seen, against the rolling speed: it must stay near 0 for the sphere to
    roll rather than slide.
    """

    deceleration_mps2: float
    max_slip_mps: float
    window_s: float


def _rolling_scene(config: Config, pair: str, diameter_m: float):
    # Starting 1 µm into the surface keeps the contact active from the first step.
    return _surface_scene(config.replace(contact={"particle_collisions": True}) if pair == "particle" else config,
                          pair, diameter_m, -1e-6)


def measure_rolling(config: Config, *, pair: str = "steel", diameter_m: float = 0.00375,
                    speed_mps: float = 1.0) -> Rolling:
    """A sphere on the level surface of ``pair`` is set rolling at ``speed_mps`` (ω = v/R, no slip).

    Returns a :class:`Rolling`; compare ``deceleration_mps2`` with
    :func:`rolling_theory`. The window is half the time the theory gives to
    stop (it needs μ_r > 0).
    """
    theory = rolling_theory(config, pair=pair)
    m, d, _ = _rolling_scene(config, pair, diameter_m)
    r = diameter_m / 2
    d.qvel[0], d.qvel[4] = speed_mps, speed_mps / r
    dt = config.solver.timestep_s
    n = max(2, int(round(0.5 * speed_mps / theory.deceleration_mps2 / dt)))
    vx, slip = np.empty(n), 0.0
    for i in range(n):
        mujoco.mj_step(m, d)
        vx[i] = d.qvel[0]
        # contact point at -r·z: its x velocity is v_x - r·ω_y (ω of a free joint in body axes, turned to world)
        omega = d.xmat[1].reshape(3, 3) @ d.qvel[3:6]
        slip = max(slip, abs(d.qvel[0] - r * omega[1]))
    t = (np.arange(n) + 1) * dt
    return Rolling(deceleration_mps2=float(-np.polyfit(t, vx, 1)[0]), max_slip_mps=slip, window_s=n * dt)


def incline_acceleration(config: Config, *, angle_deg: float, pair: str = "steel", diameter_m: float = 0.00375,
                         settle_s: float = 0.05, window_s: float = 0.2) -> float:
    """Acceleration down an incline of ``angle_deg`` of a sphere released at rest on it.

    The surface stays level and gravity is tilted instead (the same physics,
    the probes' flat plates). MuJoCo's friction constraints are damped, not
    stiff, so a sphere held by friction still creeps at a steady speed; the
    least-squares slope of its speed over ``window_s`` after ``settle_s``
    tells a creeping sphere (≈ 0) from one that rolls.
    """
    m, d, _ = _rolling_scene(config, pair, diameter_m)
    a = math.radians(angle_deg)
    g = config.material.gravity_mps2
    m.opt.gravity[:] = (g * math.sin(a), 0.0, -g * math.cos(a))
    dt = config.solver.timestep_s
    for _ in range(int(round(settle_s / dt))):
        mujoco.mj_step(m, d)
    n = max(2, int(round(window_s / dt)))
    vx = np.empty(n)
    for i in range(n):
        mujoco.mj_step(m, d)
        vx[i] = d.qvel[0]
    return float(np.polyfit((np.arange(n) + 1) * dt, vx, 1)[0])


ONSET_ACCELERATION_MPS2 = 0.001
"""A sphere whose speed grows faster than this on the incline has started to roll (creep stays < 1e-4)."""


def measure_roll_onset_deg(config: Config, *, pair: str = "steel", diameter_m: float = 0.00375,
                           tol_deg: float = 0.01) -> float:
    """The incline angle at which a sphere at rest starts to roll, by bisection to ``tol_deg``.

    Compare :func:`rolling_theory` ``onset_deg``. The bracket is 0° to
    twice the DEM onset; a sphere rolls at an angle where its
    :func:`incline_acceleration` exceeds :data:`ONSET_ACCELERATION_MPS2`.
    """
    lo, hi = 0.0, 2 * rolling_theory(config, pair=pair).onset_dem_deg
    while hi - lo > tol_deg:
        mid = (lo + hi) / 2
        rolls = incline_acceleration(config, angle_deg=mid, pair=pair, diameter_m=diameter_m) > ONSET_ACCELERATION_MPS2
        lo, hi = (lo, mid) if rolls else (mid, hi)
    return (lo + hi) / 2


# --------------------------------------------------------------------------- cost

@dataclasses.dataclass(frozen=True)
class StepCost:
    """Wall time per ``mj_step`` and the contacts it handled (mean per step)."""

    us_per_step: float
    contacts: float


def measure_step_cost(config: Config, *, n_spheres: int = 200, diameter_m: float = 0.00375,
                      steps: int = 300, repeats: int = 3, seed: int = 0, load_mps2: float = 1000.0,
                      options: Mapping[str, Any] | None = None,
                      pair_overrides: Mapping[str, Any] | None = None) -> StepCost:
    """Cost of one step of a layer of spheres sliding and colliding on the steel plate.

    ``n_spheres`` spheres lie in a square grid (gap 2 % of a diameter) on the
    plate, pressed on it with ``load_mps2`` (as the blade presses its
    particles), sliding along it at 5 ± 2 m/s with ±0.5 m/s sideways, so steel
    pairs and particle–particle contacts are active at once — a crude stand-in
    for the particles on a blade. The best of ``repeats`` timings of ``steps``
    steps, in CPU time of the calling thread (other work on the machine does
    not count; the Python loop's own overhead, ~1 µs a step, does).
    """
    rng = np.random.default_rng(seed)
    spec = _spec(config, options)
    names = []
    side = int(math.ceil(math.sqrt(n_spheres)))
    pitch = 1.02 * diameter_m
    for i in range(n_spheres):
        x = (i % side) * pitch - PLATE_HALF_LENGTH_M + 0.1
        y = (i // side) * pitch - side * pitch / 2
        names.append(f"p{i}")
        _add_sphere(spec, config, names[-1], diameter_m, (x, y, diameter_m / 2 - 1e-6))
    _add_plate(spec, config, names, pair_overrides, diameter_m=diameter_m)
    m, d = _compile(spec)
    for i in range(n_spheres):
        d.qvel[6 * i: 6 * i + 2] = (rng.uniform(3, 7), rng.uniform(-0.5, 0.5))
    g = config.material.gravity_mps2
    d.xfrc_applied[1:, 2] = -m.body_mass[1:] * max(load_mps2 - g, 0.0)
    for _ in range(20):
        mujoco.mj_step(m, d)
    best, contacts = math.inf, 0
    for _ in range(repeats):
        t0 = time.thread_time()
        for _ in range(steps):
            mujoco.mj_step(m, d)
            contacts += d.ncon
        best = min(best, time.thread_time() - t0)
    return StepCost(us_per_step=best / steps * 1e6, contacts=contacts / (steps * repeats))
