"""MJCF models of the spreader, composed from parts with ``mujoco.MjSpec``.

Each scene holds only what it needs (SPEC, "each scene contains only what it
needs"):

========== ===================================================================
``particle`` the +x disc with its blades and one particle
``single``   the +x disc, its blades, its feed inlet, the ground, a particle pool
``dual``     both discs, their inlets, the ground, a particle pool
``full``     both discs, the hopper with its outlet and feed baffle, the ground,
             a particle pool, and (``geometry.housing``) the ejection chamber
========== ===================================================================

``build_spec(..., pool=False)`` leaves a scene's particle pool out, and with it
every particle–steel ``<pair>``: the machine alone, a small file to open in
MuJoCo's viewer (``spreader-mj model --no-pool``; the committed ``models/`` are
scene ``full`` built so, by ``tools/generate_models.py``). Such a model cannot
be simulated: the stepping core needs the pool.

Names other tools rely on: bodies ``disc_px``/``disc_nx``, hinges
``disc_px_spin``/``disc_nx_spin``, blade geoms ``disc_px_blade0`` …, disc plates
``disc_px_plate``, inlet sites ``disc_px_inlet`` (the release box, or a landing set's mean
arrival point), motors ``disc_px_motor``, body
``hopper``, body ``baffle`` with joint ``baffle_slide``, geom ``ground``, pool
bodies and geoms ``particle_<i>``.

Contact design (see ``tools/calibrate_contact.py`` for the measurements): every
contact uses a one-step damper for its normal direction, ``solref = (0,
-(1+e)/dt)``, which gives restitution ``e`` at any impact speed for the step it
was computed with. Particle–steel contacts are explicit ``<pair>`` elements
because only pairs carry ``solreffriction``; particle–particle and
particle–soil contacts are ordinary geom collisions selected by
contype/conaffinity, with ``priority`` giving the ground its own soil values.

Rolling friction (``contact.*_rolling_friction`` μ_r > 0) turns a contact kind
into MuJoCo's condim 6 with coefficients μ_r·R (:func:`parts.rolling_settings`):
on each particle–steel pair with its sphere's radius, on each particle geom
(two particles get the larger one's), and on one ground plane per size class.
The hopper shell and the housing (priority steel geoms, one value for every
size) stay condim 3: no rolling friction on them.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import mujoco
import numpy as np

from spreader_mj.machine import frames
from spreader_mj.config.files import write_atomic
from spreader_mj.config.derived import inlet_velocity_mps
from spreader_mj.config.params import SCENES, Config, Run, inlet_landing_set
from spreader_mj.config.rules import allowed, out_of_range
from spreader_mj.machine.hopper import add_hopper, unit_pool_demand
from spreader_mj.machine.parts import (BIT_PARTICLE, BIT_STATIC, BLADE_RGBA, GROUND_RGBA, PARK_HEIGHT_M, PARK_SPACING_M,
                                       STEEL_RGBA, CLASS_RGBA, ground_bit, one_step_damper, particle_geom_settings,
                                       rolling_settings, steel_box, steel_pair_settings, steel_solimp)


@dataclasses.dataclass(frozen=True)
class Pool:
    """Particle bodies pre-allocated in a model, grouped by size class.

    Attributes:
      diameter_m: (P,) diameter of each pool body.
      size_class: (P,) index into ``material.size_classes_mm``.
      disc: (P,) +1/-1, the disc this body is fed to and has steel contact
        pairs with; 0 in the ``full`` scene, where material from the hopper
        may land on either disc and every body has pairs with both.
      park_pos_m: (P, 3) parking slot of each body.
    """

    diameter_m: np.ndarray
    size_class: np.ndarray
    disc: np.ndarray
    park_pos_m: np.ndarray

    @property
    def size(self) -> int:
        return len(self.diameter_m)


NO_POOL = Pool(diameter_m=np.zeros(0), size_class=np.zeros(0, int), disc=np.zeros(0, int),
               park_pos_m=np.zeros((0, 3)))
"""The layout of a scene built without its pool (``build_spec(..., pool=False)``)."""


def scene_sides(scene: str) -> tuple[int, ...]:
    """The discs a scene holds: (+1,) for one-disc scenes, (+1, -1) for two."""
    return (1,) if scene in ("particle", "single") else (1, -1)


def side_name(side: int) -> str:
    return "disc_px" if side == 1 else "disc_nx"


def unit_residence_s(config: Config) -> float:
    """How long a fed parcel holds its pool body before its hand-off to the flight model (s).

    The sum of: the fall from the inlet to the face (``inlet_gap_m`` plus
    ``inlet_height_m`` at the inlet velocity's component toward the face, at
    least 0.5 m/s), half a blade-passing period waiting for a blade, the slide
    out along it (acosh(R / r_f) / ω, a frictionless radial blade from the feed
    radius, at least R/10), and the flight out to the hand-off distance at ωR.
    At 700 rpm and the release box that is 0.050 s (measured: 0.039 s, the
    mean live count over the feed rate); at 300 rpm 0.10 s, at 1500 rpm 0.030 s.
    A landing-set feed (:func:`~spreader_mj.config.params.inlet_landing_set`) takes
    the fall and the slide from its steady states, mass-weighted: each state
    falls from its height over the blade tops (they catch it there) at its
    speed toward the face, and slides from its radius. At 700 rpm and the
    default (shipped) set that is 0.074 s (measured: 0.067 s), at 900 rpm
    0.068 s (0.060 s), at 500 rpm 0.084 s.
    """
    g, f = config.geometry, config.feed
    omega = config.operation.omega_radps
    wait = math.pi / (g.blades_per_disc * omega)
    out = config.flight.handoff_clearance_m / (omega * g.disc_radius_m)
    landings = inlet_landing_set(config)
    if landings is None:
        face_normal = frames.disc_axes(side=1, tilt_rad=math.radians(g.disc_tilt_deg))[0]
        fall = (f.inlet_gap_m + f.inlet_height_m) / max(-float(inlet_velocity_mps(config, side=1) @ face_normal), 0.5)
        return fall + wait + _slide_s(config, np.array([f.feed_radius_m])).item() + out
    states = landings.steady()
    above_blades = np.maximum(states.pos_disc_m[:, 0] - g.blade_height_m, 0.0)
    fall = above_blades / np.maximum(-states.vel_disc_mps[:, 0], 0.5)
    radius = np.hypot(states.pos_disc_m[:, 1], states.pos_disc_m[:, 2])
    return float(np.average(fall + _slide_s(config, radius), weights=states.mass_kg)) + wait + out


def _slide_s(config: Config, radius_m: np.ndarray) -> np.ndarray:
    """Time to slide out along a frictionless radial blade from ``radius_m`` (at least R/10) to the rim."""
    rim = config.geometry.disc_radius_m
    return np.arccosh(rim / np.clip(radius_m, 0.1 * rim, rim)) / config.operation.omega_radps


def _feed_fractions(config: Config) -> np.ndarray:
    """(C,) share of the fed parcels in each size class: the material's mass fractions, or a
    landing-set feed's own (mass-weighted steady states, as the inlets resample them)."""
    landings = inlet_landing_set(config)
    if landings is None:
        fractions = np.asarray(config.material.mass_fractions, float)
        return fractions / fractions.sum()
    states = landings.steady()
    sizes = np.asarray(config.material.size_classes_mm, float) / 1000
    cls = np.argmin(np.abs(states.diameter_m[:, None] - sizes[None, :]), axis=1)
    mass = np.bincount(cls, weights=states.mass_kg, minlength=len(sizes))
    return mass / mass.sum()


def default_pool_sizes(config: Config) -> np.ndarray:
    """Pool bodies per size class for one disc, sized by particles alive at once.

    ``feed.pool_size`` (when non-zero) sets the total per disc instead.

    A parcel occupies a body from release until hand-off
    (:func:`unit_residence_s`) or, without hand-off, until it lands (about
    2.5 s); the pool is the expected count plus five standard deviations of
    its Poisson fluctuation, plus 2. Every parked body costs time in every step
    (the broad-phase sweeps it, sleeping or not: docs/performance.md), so the
    pool is sized by the expected demand, not by a margin for the rare run
    that holds more: :func:`~spreader_mj.sim.simulation.simulate` regrows a
    class that runs dry and starts again, which gives the same result.
    """
    fractions = _feed_fractions(config)
    residence_s = unit_residence_s(config) if config.flight.handoff else 2.5
    rate = config.feed.parcels_per_second
    if config.run.scene == "full":
        # The hopper's outlet, not an inlet, feeds the full scene (the pile
        # itself lives in the hopper's own model, sized for the whole fill).
        rate, residence_s = unit_pool_demand(config, residence_s)
    expected = rate * residence_s * fractions
    sizes = np.ceil(expected + 5.0 * np.sqrt(expected) + 2.0)
    if config.feed.pool_size:
        # A set total keeps the classes' proportions, margins included.
        sizes = np.maximum(np.round(sizes * config.feed.pool_size / sizes.sum()), 1)
    return sizes.astype(int)


def set_options(spec: mujoco.MjSpec, config: Config) -> None:
    s, c = config.solver, config.contact
    spec.option.timestep = s.timestep_s
    spec.option.integrator = getattr(mujoco.mjtIntegrator, f"mjINT_{s.integrator.upper()}")
    spec.option.solver = getattr(mujoco.mjtSolver, f"mjSOL_{s.solver.upper()}")
    spec.option.iterations = s.iterations
    spec.option.cone = getattr(mujoco.mjtCone, f"mjCONE_{c.cone.upper()}")
    spec.option.gravity = [0.0, 0.0, -config.material.gravity_mps2]
    flags = int(mujoco.mjtEnableBit.mjENBL_SLEEP)
    if c.speculative:
        flags |= int(mujoco.mjtEnableBit.mjENBL_SPECULATIVE)
    spec.option.enableflags = flags
    q = spec.visual.quality
    q.offsamples, q.numslices, q.numstacks, q.shadowsize = 0, 8, 6, 0
    spec.visual.global_.offwidth = max(config.camera.width_px, 640)
    spec.visual.global_.offheight = max(config.camera.height_px, 480)
    spec.stat.extent = 3.0
    spec.stat.center = [0.0, 1.0, -0.3]


def _frame_quat(columns: np.ndarray) -> list[float]:
    """Quaternion of the rotation whose columns are the given orthonormal axes."""
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(columns).reshape(-1))
    return q.tolist()


def _disc_body_axes(side: int, tilt_rad: float) -> np.ndarray:
    """Right-handed body frame of a disc: columns (x′, z′ × x′, z′)."""
    ax = frames.disc_axes(side=side, tilt_rad=tilt_rad)
    return np.column_stack([ax[0], np.cross(ax[2], ax[0]), ax[2]])


def _add_disc(spec: mujoco.MjSpec, config: Config, side: int) -> list[str]:
    """A spinning disc with its blades and inlet site; returns its steel geom names."""
    g, op = config.geometry, config.operation
    name = side_name(side)
    tilt = math.radians(g.disc_tilt_deg)
    tau = math.radians(g.tau_deg)
    centre = frames.disc_centre(side=side, spacing_m=g.disc_spacing_m)
    body_axes = _disc_body_axes(side, tilt)
    body = spec.worldbody.add_body(name=name, pos=centre.tolist(), quat=_frame_quat(body_axes))
    body.add_joint(name=f"{name}_spin", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[1, 0, 0])
    to_local = body_axes.T  # world vector -> body coordinates
    plate = body.add_geom(
        name=f"{name}_plate", type=mujoco.mjtGeom.mjGEOM_CYLINDER,
        size=[g.disc_radius_m, g.disc_thickness_m / 2, 0],
        pos=[-g.disc_thickness_m / 2, 0, 0], quat=_frame_quat(np.column_stack([(0, 0, -1), (0, 1, 0), (1, 0, 0)])),  # cylinder axis = x′
        density=config.material.steel_density_kgpm3, rgba=STEEL_RGBA)
    plate.contype = plate.conaffinity = 0
    steel = [plate.name]
    span = g.disc_radius_m - g.blade_root_radius_m
    r_mid = g.blade_root_radius_m + span / 2
    for k in range(g.blades_per_disc):
        phi = 2 * math.pi * k / g.blades_per_disc
        axes = frames.blade_axes(side=side, tilt_rad=tilt, phi_rad=phi)
        radial = axes[2]
        up = axes.T @ frames.blade_up(tau)
        centre_w = radial * r_mid + up * (g.blade_height_m / 2)
        columns = np.column_stack([radial, up, np.cross(radial, up)])
        blade = body.add_geom(
            name=f"{name}_blade{k}", type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[span / 2, g.blade_height_m / 2, g.blade_thickness_m / 2],
            pos=(to_local @ centre_w).tolist(), quat=_frame_quat(to_local @ columns),
            density=config.material.steel_density_kgpm3, rgba=BLADE_RGBA)
        blade.contype = blade.conaffinity = 0
        steel.append(blade.name)
    f = config.feed
    landings = inlet_landing_set(config)
    if landings is None:  # the release box
        inlet = (frames.face_direction(side=side, tilt_rad=tilt, phi_rad=math.radians(f.feed_phi_deg)) * f.feed_radius_m
                 + frames.disc_axes(side=side, tilt_rad=tilt)[0] * f.inlet_gap_m)
        size = max(f.feed_spread_m, 0.005)
    else:  # a landing set arrives over a wide arc: mark its mean arrival point, small
        states = landings.steady().for_disc(side)
        mean = np.average(states.pos_disc_m, axis=0, weights=states.mass_kg)
        inlet, size = mean @ frames.disc_axes(side=side, tilt_rad=tilt), 0.01
    spec.worldbody.add_site(name=f"{name}_inlet", pos=(centre + inlet).tolist(),
                            size=[size, 0, 0], rgba=(0.2, 0.9, 0.2, 0.3))
    act = spec.add_actuator(name=f"{name}_motor", target=f"{name}_spin",
                            trntype=mujoco.mjtTrn.mjTRN_JOINT)
    act.set_to_velocity(kv=op.spin_kp)
    return steel


def add_ground(spec: mujoco.MjSpec, config: Config) -> None:
    """The soil: plane ``ground`` at z = -H, with priority so that its own contact values govern.

    With ``contact.soil_rolling_friction`` > 0 each size class k gets its own
    coincident plane (``ground`` for class 0, ``ground_<k>`` for the others,
    drawn transparent) carrying that class's μ_r·R, touched only through the
    class's bit (:func:`~spreader_mj.machine.parts.ground_bit`).
    """
    c = config.contact
    rolling = c.soil_rolling_friction > 0
    radii = [d / 2000 for d in config.material.size_classes_mm] if rolling else [0.0]
    for k, radius in enumerate(radii):
        condim, spin, roll = rolling_settings(c.soil_rolling_friction, radius)
        ground = spec.worldbody.add_geom(
            name="ground" if k == 0 else f"ground_{k}", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[0, 0, 1],
            pos=[0, 0, -config.geometry.disc_height_m], rgba=GROUND_RGBA if k == 0 else (0, 0, 0, 0),
            condim=condim, friction=[c.soil_friction, spin, roll],
            solref=one_step_damper(c.soil_restitution, config.solver.timestep_s, c.recovery_timeconst_s),
            solimp=steel_solimp(config))
        ground.contype, ground.conaffinity, ground.priority = ground_bit(config, k), 0, 1


def _add_housing(spec: mujoco.MjSpec, config: Config) -> None:
    """Assumption: a back wall on the far (-y) side and end walls beyond both discs.

    The study's ejection chamber is not dimensioned; this shell only stops
    material that leaves toward -y or past the outer disc tops.
    """
    g = config.geometry
    body = spec.worldbody.add_body(name="housing")
    reach = g.disc_spacing_m / 2 + g.disc_radius_m + 0.05
    t = 0.003
    steel_box(body, "housing_back", (0, -g.disc_radius_m - 0.04, 0), (reach, t, g.disc_radius_m + 0.05), config)
    for sign, tag in ((1, "px"), (-1, "nx")):
        steel_box(body, f"housing_end_{tag}", (sign * reach, 0, 0),
             (t, g.disc_radius_m + 0.04, g.disc_radius_m + 0.05), config)


def _add_pool(spec: mujoco.MjSpec, config: Config, scene: str, steel: dict[int, list[str]],
              *, point_mass: bool, per_class=None) -> Pool:
    """Pre-allocated, parked particle bodies and their steel contact pairs (``per_class``: bodies per
    size class and disc, :func:`default_pool_sizes` if None)."""
    m, c = config.material, config.contact
    sides = scene_sides(scene)
    if scene == "particle":
        diameters, classes, discs = [_reference_diameter(config)], [0], [1]
    else:
        per_class = default_pool_sizes(config) if per_class is None else np.asarray(per_class, int)
        diameters, classes, discs = [], [], []
        for side in ((0,) if scene == "full" else sides):
            for k, count in enumerate(per_class * (len(sides) if scene == "full" else 1)):
                diameters += [m.size_classes_mm[k] / 1000] * int(count)
                classes += [k] * int(count)
                discs += [side] * int(count)
    n = len(diameters)
    park = np.column_stack([np.arange(n) * PARK_SPACING_M - n * PARK_SPACING_M / 2,
                            np.full(n, 5.0), np.full(n, PARK_HEIGHT_M)])
    pp = c.particle_collisions and scene != "particle"
    for i in range(n):
        body = spec.worldbody.add_body(name=f"particle_{i}", pos=park[i].tolist(),
                                       gravcomp=1.0, sleep=mujoco.mjtSleepPolicy.mjSLEEP_INIT)
        if point_mass:
            for axis, jname in zip(np.eye(3), "xyz"):
                body.add_joint(name=f"particle_{i}_{jname}", type=mujoco.mjtJoint.mjJNT_SLIDE,
                               axis=axis.tolist())
        else:
            body.add_freejoint(name=f"particle_{i}")
        geom = body.add_geom(
            name=f"particle_{i}", type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[diameters[i] / 2, 0, 0],
            density=m.particle_density_kgpm3, rgba=CLASS_RGBA[classes[i] % len(CLASS_RGBA)],
            **particle_geom_settings(config, radius_m=diameters[i] / 2))
        geom.contype = BIT_PARTICLE if pp else 0
        geom.conaffinity = (BIT_PARTICLE if pp else 0) | BIT_STATIC | ground_bit(config, classes[i])
        pair = steel_pair_settings(config, radius_m=diameters[i] / 2)
        # Every disc's steel, not only its own inlet's: a particle struck across the gap (by the
        # other stream, or fed high, as a measured landing set is) would pass through it.
        for target in (g for side in sides for g in steel[side]):
            spec.add_pair(geomname1=target, geomname2=geom.name, **pair)
    return Pool(diameter_m=np.asarray(diameters, float), size_class=np.asarray(classes, int),
                disc=np.asarray(discs, int), park_pos_m=park)


def _reference_diameter(config: Config) -> float:
    """Diameter of a sphere of the single-particle model's mass and density."""
    m = config.material
    return float((6 * m.reference_particle_mass_kg / (math.pi * m.particle_density_kgpm3)) ** (1 / 3))


def _add_keyframe(spec: mujoco.MjSpec, model: mujoco.MjModel, config: Config, sides) -> None:
    """Keyframe ``spinning``: discs at speed, motors commanding it, baffle closed."""
    omega = config.operation.omega_radps
    qpos = model.qpos0.copy()
    qvel = np.zeros(model.nv)
    ctrl = np.zeros(model.nu)
    for side in sides:
        name = side_name(side)
        jnt = model.joint(f"{name}_spin")
        qvel[model.jnt_dofadr[jnt.id]] = side * omega
        ctrl[model.actuator(f"{name}_motor").id] = side * omega
    spec.add_key(name="spinning", qpos=qpos.tolist(), qvel=qvel.tolist(), ctrl=ctrl.tolist())


DEEPEST_CONTACT_SENSOR = "deepest_contact"


def _add_deepest_contact_sensor(spec: mujoco.MjSpec) -> None:
    """The most negative ``dist`` of all contacts, computed by MuJoCo in every step.

    The stepping core's penetration guard reads this one number at each look
    and measures overlaps from the geometry only when it is deep enough to matter.
    """
    spec.add_sensor(name=DEEPEST_CONTACT_SENSOR, type=mujoco.mjtSensor.mjSENS_CONTACT,
                    objtype=mujoco.mjtObj.mjOBJ_XBODY, objname="world",  # subtree of the world: every contact
                    intprm=[8, 1, 1])  # data = dist, reduce = mindist, num = 1


def build_spec(config: Config, *, scene: str | None = None, point_mass: bool = False,
               pool: bool = True, pool_sizes=None) -> tuple[mujoco.MjSpec, Pool]:
    """Compose the MjSpec of a scene.

    Args:
      config: validated parameters.
      scene: one of ``particle``, ``single``, ``dual``, ``full``; defaults to
        ``config.run.scene``.
      point_mass: give pool particles three slide joints instead of a free
        joint, so they cannot rotate (the study's point-mass model).
      pool: False leaves the particle pool and its steel pairs out (the
        machine alone, for viewing; nothing can be fed to it).
      pool_sizes: (K,) pool bodies per size class and disc, instead of
        :func:`default_pool_sizes` (the simulation's regrown pool).

    Returns:
      (spec, pool): the spec (not compiled) and the particle pool layout
      (empty without the pool).
    """
    scene = scene or config.run.scene
    if scene not in SCENES:
        raise out_of_range("scene", scene, allowed(Run, "scene"))
    spec = mujoco.MjSpec()
    spec.modelname = model_name(scene, config.geometry.tau_deg, pool=pool)
    set_options(spec, config)
    spec.worldbody.add_light(name="sun", pos=[0, 3, 4], dir=[0, -0.6, -0.8], type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL,
                             castshadow=0)
    sides = scene_sides(scene)
    steel = {side: _add_disc(spec, config, side) for side in sides}
    if scene != "particle":
        add_ground(spec, config)
    if scene == "full":
        add_hopper(spec, config)
    if scene == "full" and config.geometry.housing:
        _add_housing(spec, config)
    layout = _add_pool(spec, config, scene, steel, point_mass=point_mass, per_class=pool_sizes) if pool else NO_POOL
    _add_deepest_contact_sensor(spec)
    model = spec.compile()
    _add_keyframe(spec, model, config, sides)
    return spec, layout


def build_model(config: Config, *, scene: str | None = None, point_mass: bool = False,
                pool: bool = True, pool_sizes=None) -> tuple[mujoco.MjModel, mujoco.MjSpec, Pool]:
    """Compile a scene; returns (model, spec, pool). Arguments as :func:`build_spec`."""
    spec, layout = build_spec(config, scene=scene, point_mass=point_mass, pool=pool, pool_sizes=pool_sizes)
    return spec.compile(), spec, layout


def model_name(scene: str, tau_deg: float, *, pool: bool = True) -> str:
    """``spreader_<scene>_tau<τ>``, with ``_nopool`` before ``_tau`` for a scene without its pool."""
    return f"spreader_{scene}{'' if pool else '_nopool'}_tau{tau_deg:g}"


def model_filename(scene: str, tau_deg: float, *, pool: bool = True) -> str:
    """The file :func:`write_model` is given for a scene: :func:`model_name` + ``.xml``."""
    return model_name(scene, tau_deg, pool=pool) + ".xml"


def write_model(spec: mujoco.MjSpec, path: str | Path) -> Path:
    """Write the spec's MJCF atomically (:func:`~spreader_mj.config.files.write_atomic`)."""
    return write_atomic(path, spec.to_xml())
