"""The stepping core: MuJoCo steps, the particle pool, hand-off to flight, and guards.

:class:`Stepper` advances one compiled scene. Between MuJoCo steps it releases
planned parcels from the pool, records each parcel's events (first contact,
exit, hand-off, landing) into an :class:`~spreader_mj.sim.events.Events` table,
parks finished bodies back in the pool, and runs guards that refuse to produce
garbage:

=================  =========================================================
``non_finite``     NaN or inf anywhere in the state
``tunnelling``     a particle centre crossed the mid-plane of a blade or disc
                   plate between two steps while inside its outline
``penetration``    a contact deeper than ``solver.max_penetration_ratio`` of
                   the particle radius
``energy``         a particle faster than the machine can make it: more than
                   ``2.5·ω·R`` (a rebound off the blade tip at e = 1 gives 2ωR)
                   plus the fastest release speed plus free fall from the hopper
``pool``           more parcels alive than the pool holds
``feed``           a parcel's inlet patch blocked (by blades or particles) for
                   longer than ``FEED_BLOCK_PERIODS`` blade passings
=================  =========================================================

The tunnelling and penetration guards look at every step, or every few steps
at small steps (``TUNNEL_CHECK_S``: a crossing cannot be mistaken for going
round an edge): a look gathers the watched centres and the disc angles out of
``qpos`` (the plates' frames follow from the angles) and reads the deepest
contact's distance (a MuJoCo sensor; overlaps are measured from the geometry
only when it is deep enough to matter); a round's looks are judged for
tunnelling together at its end, naming the time of the crossing.
``non_finite`` and ``energy`` (states that persist: MuJoCo's warning counters
stay set, a too-fast particle stays fast), the bookkeeping and the feed run
every ``solver.guard_interval_steps`` steps, so event times have that
resolution (4 ms by default) except the exit, which is carried back to the
rim, and landings, extrapolated to the ground. The exit is the first time a
parcel that has been within the rim's sphere (radius R about its disc
centre), or has touched the unit, is found beyond it; the first contact is
the first round at which it touches the unit, or at which it is found kicked
(a velocity change beyond gravity's and the held drag's) within the unit's
reach: a blade strike between two rounds is not missed. A violated guard raises
:class:`GuardError` naming the guard, the time and what tripped it.

Hand-off: a particle farther than ``R + flight.handoff_clearance_m`` from every
disc centre (and outside the hopper's reach), moving away from all of them,
faster than 0.5 m/s, can no longer touch the unit; its state goes to the
flight model and its body back to the pool.
"""

from __future__ import annotations

import bisect
import dataclasses
import math
import time

import mujoco
import numpy as np

from spreader_mj.sim import events as ev
from spreader_mj.machine import frames
from spreader_mj.config.derived import parcel_mass_kg, sphere_mass_kg
from spreader_mj.sim.feeding import FeedPlan, PoolSlots, PoolExhausted
from spreader_mj.sim.flight import FlightModel, air_acceleration_from_factors
from spreader_mj.machine.model import DEEPEST_CONTACT_SENSOR, Pool, scene_sides, side_name
from spreader_mj.config.params import Config

_UNSTABLE = (mujoco.mjtWarning.mjWARN_BADQPOS, mujoco.mjtWarning.mjWARN_BADQVEL,
             mujoco.mjtWarning.mjWARN_BADQACC)
_UNSTABLE_SLICE = slice(int(_UNSTABLE[0]), int(_UNSTABLE[-1]) + 1)  # consecutive in mjtWarning
TUNNEL_CHECK_S = 1e-4
"""The tunnelling guard looks at least this often. Going round a plate's edge
from one face to the other takes a path of at least the plate's thickness plus
twice the sphere's diameter (> 6.5 mm for the 4 mm blades and 1.25 mm spheres),
more than 0.2 ms even at 30 m/s relative speed: a side change between two
looks 0.1 ms apart whose chord meets the plate inside its outline is
tunnelling, not an edge."""
_THIS_AND_NEXT = np.array([[0], [1]])  # (s + it: looks s and s + 1; np.stack's Python costs 35 us cold)
KICK_MPS = 0.5
MIN_HANDOFF_SPEED_MPS = 0.5
FEED_BLOCK_PERIODS = 2.0
"""A parcel whose whole inlet patch stays blocked for this many blade-passing
periods (plus 10 ms) stops the run (guard ``feed``): a blade crossing the
patch alone blocks it for up to half a period."""
LOST_DISTANCE_M = 200.0


def _dots(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise dot products of (n, 3) arrays."""
    return (a * b).sum(axis=1)


def _in_axes(rel: np.ndarray, xmat: np.ndarray) -> np.ndarray:
    """``rel @ xmat`` row by row: offsets (..., 3) in the frames ``xmat`` (..., 3, 3) (MuJoCo's
    geom_xmat, columns the axes). A broadcast product: numpy's batched matmul is a cold code
    path of its own right after mj_step."""
    return (rel[..., None] * xmat).sum(axis=-2)


class GuardError(RuntimeError):
    """A guard stopped the run: ``guard`` names it, ``time_s`` says when."""

    def __init__(self, guard: str, time_s: float, detail: str):
        super().__init__(f"guard '{guard}' stopped the run at t = {time_s:.5f} s: {detail}")
        self.guard, self.time_s, self.detail = guard, time_s, detail


@dataclasses.dataclass
class Handoff:
    """Particles handed to the flight model: per round that handed any off, the parcel
    indices, the round's time and the states at hand-off (joined by :meth:`arrays`)."""

    parcel: list = dataclasses.field(default_factory=list)
    time_s: list = dataclasses.field(default_factory=list)
    pos_m: list = dataclasses.field(default_factory=list)
    vel_mps: list = dataclasses.field(default_factory=list)
    angvel_radps: list = dataclasses.field(default_factory=list)

    def add(self, parcel: np.ndarray, t: float, pos: np.ndarray, vel: np.ndarray, angvel: np.ndarray) -> None:
        self.parcel.append(parcel)
        self.time_s.append(t)
        self.pos_m.append(pos)
        self.vel_mps.append(vel)
        self.angvel_radps.append(angvel)

    def arrays(self):
        """(parcel (n,), time_s (n,), pos_m (n, 3), vel_mps (n, 3), angvel_radps (n, 3))."""
        if not self.parcel:
            return np.zeros(0, int), np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3))
        time_s = np.repeat(self.time_s, [len(p) for p in self.parcel])
        parcel, pos, vel, angvel = (np.concatenate(part) for part in (self.parcel, self.pos_m, self.vel_mps,
                                                                      self.angvel_radps))
        return parcel, time_s, pos, vel, angvel


@dataclasses.dataclass
class Frame:
    """Particles inside MuJoCo at one recorded time (for recordings and renders)."""

    time_s: float
    parcel: np.ndarray
    pos_m: np.ndarray
    disc_angle_rad: np.ndarray
    qpos: np.ndarray | None = None


def _pool_pairs(model: mujoco.MjModel, geom: np.ndarray, geom_to_slot: np.ndarray):
    """The pool's explicit contact pairs as built, as parked, and per slot.

    MuJoCo evaluates every explicit pair each step unless neither body is
    awake, and the pool's particle-steel pairs cost more than the particles
    (118 of 188 us a step with 290 parked bodies). A parked body's pairs are
    pointed at it and the next pool body (parked far apart: never in contact,
    skipped once both sleep) and restored on release.

    Returns (built (npair, 2) geom ids, parked (npair, 2) geom ids, (P, K)
    pair rows of each slot). Every pool body has the same K pairs (with its
    disc's or the unit's steel).
    """
    size = len(geom)
    owner = np.maximum(geom_to_slot[model.pair_geom1], geom_to_slot[model.pair_geom2])
    built = np.stack([model.pair_geom1, model.pair_geom2], axis=1)
    parked = built.copy()
    mine = owner >= 0
    if size > 1:  # a lone body would be paired with itself, which MuJoCo collides
        parked[mine] = np.stack([geom[owner[mine]], geom[(owner[mine] + 1) % size]], axis=1)
    counts = np.bincount(owner[mine], minlength=size)
    if size and (counts != counts[0]).any():
        raise ValueError("every pool body must have the same number of explicit contact pairs")
    rows = np.flatnonzero(mine)[np.argsort(owner[mine], kind="stable")]
    return built, parked, rows.reshape(size, -1) if size else np.zeros((0, 0), int)


class Stepper:
    """Advance one scene with its feed plan; see the module docstring.

    Args:
      model, data: the compiled scene, ``data`` reset to keyframe ``spinning``.
      pool: the scene's pool layout (from :func:`spreader_mj.machine.model.build_spec`).
      config: validated parameters.
      plan: parcels to release (may be empty, e.g. for the hopper scene).
      frame_times: times at which to record a :class:`Frame`.
      keep_qpos_at: times whose frames also keep the full ``qpos`` (renders).
    """

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData, pool: Pool, config: Config,
                 plan: FeedPlan, *, frame_times=(), keep_qpos_at=()):
        self.m, self.d, self.pool, self.config, self.plan = model, data, pool, config, plan
        g = config.geometry
        self.dt = model.opt.timestep
        self.interval = config.solver.guard_interval_steps
        self.tunnel_every = max(1, int(math.floor(TUNNEL_CHECK_S / self.dt + 1e-9)))
        self.sides = scene_sides(config.run.scene)
        self.omega = config.operation.speed_rpm * math.pi / 30
        self.tilt = math.radians(g.disc_tilt_deg)
        self.R = g.disc_radius_m
        self.slots = PoolSlots(pool)

        names = [f"particle_{i}" for i in range(pool.size)]
        self.body = np.array([model.body(n).id for n in names], int)
        self.geom = np.array([model.geom(n).id for n in names], int)
        jnt = model.body_jntadr[self.body]
        self.qadr = model.jnt_qposadr[jnt]
        self.vadr = model.jnt_dofadr[jnt]
        self.free = model.jnt_type[jnt[0]] == mujoco.mjtJoint.mjJNT_FREE if pool.size else True
        self._qpos_xyz = self.qadr[:, None] + np.arange(3)  # (pool, 3) addresses of each body's position
        self._qvel_xyz = self.vadr[:, None] + np.arange(3)
        self._qpos_quat = self.qadr[:, None] + np.arange(3, 7)
        self.radius = pool.diameter_m / 2
        self.geom_to_slot = np.full(model.ngeom, -1, int)
        self.geom_to_slot[self.geom] = np.arange(pool.size)
        self.geom_radius = np.full(model.ngeom, np.inf)  # particles' radii, inf elsewhere
        self.geom_radius[self.geom] = model.geom_size[self.geom, 0]
        self.r_min = float(self.geom_radius.min()) if pool.size else 0.0
        self._r_max = float(self.radius.max()) if pool.size else 0.0
        self._geom_radius_list, self._geom_slot_list = self.geom_radius.tolist(), self.geom_to_slot.tolist()
        self._deepest = model.sensor_adr[model.sensor(DEEPEST_CONTACT_SENSOR).id]
        self._deep_trigger = 0.0
        self.slot_parcel = np.full(pool.size, -1, int)
        self._active = None
        # MjData's and MjModel's buffers, allocated once with them: no attribute lookups per round
        self._qpos, self._qvel, self._xfrc = data.qpos, data.qvel, data.xfrc_applied
        self._warnings = data.warning.number
        self._gravcomp, self._pair_geom1, self._pair_geom2 = model.body_gravcomp, model.pair_geom1, model.pair_geom2
        self._geom_size, self._geom_type = model.geom_size, model.geom_type
        self._geom_xpos, self._geom_xmat = data.geom_xpos, data.geom_xmat.reshape(-1, 3, 3)
        self._qvel_dofs = self.vadr[:, None] + np.arange(6 if self.free else 3)  # (pool, dofs) of each body
        self._pair_built, self._pair_parked, self._slot_pairs = _pool_pairs(model, self.geom, self.geom_to_slot)
        self._point_pairs(np.arange(pool.size), self._pair_parked)  # the whole pool starts parked

        self.centres = np.array([frames.disc_centre(side=s, spacing_m=g.disc_spacing_m) for s in self.sides])
        self.spin_dof = np.array([model.jnt_dofadr[model.joint(f"{side_name(s)}_spin").id] for s in self.sides])
        self.spin_qpos = np.array([model.jnt_qposadr[model.joint(f"{side_name(s)}_spin").id] for s in self.sides])
        self.blade_phase = 2 * np.pi * np.arange(g.blades_per_disc) / g.blades_per_disc

        # Steel the tunnelling guard watches: (geom id, half extents in its
        # plate plane, kind) — boxes check |x|,|y|, cylinders the radius.
        steel = []
        for s in self.sides:
            n = side_name(s)
            steel.append(model.geom(f"{n}_plate").id)
            steel += [model.geom(f"{n}_blade{k}").id for k in range(g.blades_per_disc)]
        self.steel = np.array(steel, int)
        self.steel_is_box = model.geom_type[self.steel] == mujoco.mjtGeom.mjGEOM_BOX
        # half extents of each plate's bounding box in its own axes (a cylinder: radius in x and y)
        self.steel_box = model.geom_size[self.steel].copy()
        self.steel_box[~self.steel_is_box, 1:] = model.geom_size[self.steel[~self.steel_is_box]][:, [0, 1]]
        # The steel's frames as MuJoCo keeps them (views: model.build_spec adds a scene's
        # plates and blades one after another).
        first, last = int(self.steel.min()), int(self.steel.max()) + 1
        if not np.array_equal(self.steel, np.arange(first, last)):
            raise ValueError("the discs' plates and blades must be consecutive geoms")
        self._steel_xpos = data.geom_xpos[first:last]
        self._steel_xmat = data.geom_xmat[first:last].reshape(-1, 3, 3)
        self.unit_geom = np.zeros(model.ngeom, bool)
        self.unit_geom[self.steel] = True
        self._unit_geom_list = self.unit_geom.tolist()
        self.was_inside = np.zeros(pool.size, bool)
        self.round_vel = np.zeros((pool.size, 3))
        self.round_air = np.zeros((pool.size, 3))  # air acceleration held over the current round
        self.round_time = np.zeros(pool.size)
        self._watch = np.zeros(0, int)
        self._plate_frames(model)
        # A look gathers the disc angles and the watched centres out of qpos into one
        # compact row: qpos is in cache right after mj_step, and the round's judge then
        # reads a few contiguous rows. Angles and centres are of the same instant
        # (geom_xpos lags qpos by a step); the plates' frames follow from the angles.
        looks = self.interval + 1  # at most one look per step, plus the round's first
        self._look_q = np.zeros((looks, len(self.sides) + 3 * pool.size))
        self._look_idx = self.spin_qpos.copy()  # the qpos each look gathers: angles, then centres
        self._look_rows = self._look_q[:, :len(self._look_idx)]
        self._look_clock = (0.0, 1, 0)  # the round's start, steps between looks, steps: when look i was taken
        self._looks = 1
        self._sensordata = data.sensordata
        self.reach = [(c, self.R + config.flight.handoff_clearance_m) for c in self.centres]
        if config.run.scene == "full":
            h = config.hopper
            centre = np.array([0.0, 0.0, h.outlet_height_m + h.height_m / 2])
            half_diag = math.sqrt((h.width_m / 2) ** 2 + (h.depth_m / 2) ** 2 + (h.height_m / 2 + 0.03) ** 2)
            self.reach.append((centre, half_diag + config.flight.handoff_clearance_m))

        self._v_machine = (2.5 * self.omega * self.R
                           + math.sqrt(2 * config.material.gravity_mps2 * (g.disc_height_m + 2.0)) + 5.0)
        self.v_max = self._v_machine + config.feed.inlet_speed_mps
        self.disc_axes = np.stack([frames.disc_axes(side=s, tilt_rad=self.tilt) for s in self.sides])
        self._side_sign = np.asarray(self.sides)
        self.max_release_delay_allowed_s = FEED_BLOCK_PERIODS * 2 * math.pi / (g.blades_per_disc * self.omega) + 0.01
        self.ground_z = -g.disc_height_m
        self.flight = FlightModel.from_config(config)
        self.mass = model.body_mass[self.body]
        rho = config.material.particle_density_kgpm3
        self._drag_k = self.flight.drag_factor(pool.diameter_m, rho)[:, None]  # (pool, 1)
        self._magnus_c = np.broadcast_to(self.flight.magnus_factor(rho), (pool.size, 1))
        self.gravity = np.array([0.0, 0.0, -config.material.gravity_mps2])

        self.events = ev.Events.allocate(plan.size)
        self.events.disc[:] = plan.disc
        self.events.diameter_m[:] = np.asarray(config.material.size_classes_mm)[plan.size_class] / 1000
        self.events.mass_kg[:] = parcel_mass_kg(config)
        self.events.count[:] = self.events.mass_kg / sphere_mass_kg(self.events.diameter_m,
                                                                    config.material.particle_density_kgpm3)
        self.next_release = 0
        self._plan_times = plan.time_s.tolist()
        self._plan_kinds = list(zip(plan.disc.tolist(), plan.size_class.tolist()))  # what PoolSlots.take asks
        # What a release needs of each planned parcel, worked out once for the plan: its
        # disc, radius, and how long it may be advanced (half its way to the face).
        which = self._disc_index(plan.disc)
        normal = self.disc_axes[which, 0]
        self._plan_radius = self.events.diameter_m / 2
        gap = _dots(plan.pos_m - self.centres[which], normal) - self._plan_radius
        approach = np.maximum(-_dots(plan.vel_mps, normal), 1e-9)
        self._plan_advance_s = 0.5 * np.maximum(gap, 0.0) / approach
        self._round_s = self.interval * self.dt
        if plan.size:  # a released parcel enters at most one round of free fall faster than planned
            speed = math.sqrt(float(_dots(plan.vel_mps, plan.vel_mps).max()))
            self.v_max = max(self.v_max, self._v_machine + speed + config.material.gravity_mps2 * self._round_s)
        self.handoff = Handoff()
        self.frames: list[Frame] = []
        self.frame_times = sorted(float(t) for t in frame_times)
        self.keep_qpos_at = {round(float(t), 9) for t in keep_qpos_at}
        self._frame_i = 0
        self.disc_speed_error = 0.0
        self.max_release_delay_s = 0.0
        self.max_penetration_ratio = 0.0
        self.max_squeeze_ratio = 0.0
        self.steps = 0
        self.wall_mujoco_s = 0.0
        self._exits_pending: list = []
        self._spin_dof_sign = list(zip(self.spin_dof.tolist(), self.sides))
        self.round_hooks: list = []
        """Callables ``hook(t)`` run at the start of every bookkeeping round, before the
        feed (the full scene's hopper, :mod:`spreader_mj.sim.hopper`, drives its fill,
        baffle and outlet from here)."""
        self.step_hooks: list = []
        """Callables ``hook(t)`` run after every single MuJoCo step (observers such as
        :func:`spreader_mj.study.accuracy.run_particle`'s recorder); while there are any,
        the core steps one step at a time and the tunnelling guard looks every step."""

    # -- state access ---------------------------------------------------------

    def _positions(self, slots: np.ndarray) -> np.ndarray:
        q = self._qpos[self._qpos_xyz[slots]]
        return q if self.free else q + self.pool.park_pos_m[slots]

    def _velocities(self, slots: np.ndarray) -> np.ndarray:
        return self._qvel[self._qvel_xyz[slots]]

    def _angvel(self, slots: np.ndarray) -> np.ndarray:
        if not self.free:
            return np.zeros((len(slots), 3))
        return self._qvel[self._qvel_xyz[slots] + 3]

    def active_slots(self) -> np.ndarray:
        """(A,) the slots in the scene, ascending (kept until a release or a park changes them)."""
        if self._active is None:
            self._active = (self.slot_parcel >= 0).nonzero()[0]
        return self._active

    # -- pool -----------------------------------------------------------------

    def place(self, slot: int, pos, vel, angvel=(0.0, 0.0, 0.0)) -> None:
        """Put a pool body in the scene with the given state (world frame)."""
        # A particle brings its own energy: the bound covers it plus the machine's.
        self.v_max = max(self.v_max, self._v_machine + float(np.linalg.norm(vel)))
        self._place(np.array([slot]), np.reshape(pos, (1, 3)), np.reshape(vel, (1, 3)), np.reshape(angvel, (1, 3)))

    def _place(self, slots: np.ndarray, pos: np.ndarray, vel: np.ndarray, angvel: np.ndarray | None) -> None:
        """Put pool bodies ``slots`` (n,) in the scene: ``pos``, ``vel``, ``angvel`` (n, 3) or None (at rest).
        The energy bound ``v_max`` must already cover ``vel``."""
        self.round_vel[slots] = vel
        self.round_air[slots] = 0.0
        self.round_time[slots] = self.d.time
        self._gravcomp[self.body[slots]] = 0.0
        self._point_pairs(slots, self._pair_built)
        if self.free:
            self._qpos[self._qpos_xyz[slots]] = pos
            self._qpos[self._qpos_quat[slots]] = (1.0, 0.0, 0.0, 0.0)
            self._qvel[self._qvel_xyz[slots]] = vel
            self._qvel[self._qvel_xyz[slots] + 3] = 0.0 if angvel is None else angvel
        else:
            self._qpos[self._qpos_xyz[slots]] = pos - self.pool.park_pos_m[slots]
            self._qvel[self._qvel_xyz[slots]] = vel

    def _point_pairs(self, slots: np.ndarray, geoms: np.ndarray) -> None:
        rows = self._slot_pairs[slots].ravel()
        self._pair_geom1[rows] = geoms[rows, 0]
        self._pair_geom2[rows] = geoms[rows, 1]

    def _park(self, slots: np.ndarray) -> None:
        self._qpos[self._qpos_xyz[slots]] = self.pool.park_pos_m[slots] if self.free else 0.0
        self._qvel[self._qvel_dofs[slots]] = 0.0
        body = self.body[slots]
        self._gravcomp[body] = 1.0
        self._xfrc[body] = 0.0
        self._point_pairs(slots, self._pair_parked)
        self.slot_parcel[slots] = -1
        self._active = None
        self.was_inside[slots] = False
        self.slots.give(slots)

    def _clear_of_plates(self, points: np.ndarray, radius: np.ndarray) -> np.ndarray:
        """(P,) whether spheres of ``radius`` (P,) at ``points`` (P, 3) keep clear of every plate.

        The clearance covers how far a blade sweeps in one step at the release
        point, so a parcel is never released inside a blade (a blade that
        reaches it later is an ordinary collision).
        """
        local = _in_axes(points[:, None, :] - self._steel_xpos, self._steel_xmat)  # (P, G, 3)
        out = np.maximum(np.abs(local) - self.steel_box, 0.0)
        to_centre = points[:, None, :] - self.centres[None]
        reach = radius + self.omega * self.dt * np.sqrt((to_centre * to_centre).sum(axis=2).min(axis=1))
        return ((out * out).sum(axis=2) > (reach * reach)[:, None]).all(axis=1)  # squared distances to the plates

    @staticmethod
    def _overlaps(points: np.ndarray, radius: np.ndarray, others: np.ndarray, other_r: np.ndarray) -> np.ndarray:
        """(P, A) whether spheres of ``radius`` (P,) at ``points`` (P, 3) overlap those of
        ``other_r`` (A,) at ``others`` (A, 3)."""
        d = points[:, None, :] - others[None]
        return (d * d).sum(axis=2) < (radius[:, None] + other_r[None]) ** 2

    def _release(self, t: float) -> None:
        """Release the parcels due by ``t`` in order; one whose planned point and
        alternatives (``plan.alt_pos_m``) are all blocked waits a round, and so do
        those after it.

        Releases happen at rounds, so a parcel enters in the state it would have
        reached flying freely (gravity; drag is negligible at inlet speeds) from
        its planned time, for at most one round and half its way to the face:
        the parcels of a round arrive spread over it as planned, not in one clump.
        """
        plan = self.plan
        i0 = self.next_release
        i1 = bisect.bisect_right(self._plan_times, t)
        if i1 <= i0:
            return
        active = self.active_slots()
        late = np.minimum(np.minimum(t - plan.time_s[i0:i1], self._round_s), self._plan_advance_s[i0:i1])[:, None]
        vel = plan.vel_mps[i0:i1] + self.gravity * late
        shift = ((plan.vel_mps[i0:i1] + 0.5 * self.gravity * late) * late)[:, None, :]
        radius = self._plan_radius[i0:i1]
        # Most rounds every planned point keeps clear of the particles in the scene, of
        # the other planned points (the plan spaced them, but postponed parcels may meet
        # later ones) and of the plates: they are taken at once. Otherwise every candidate
        # point (planned first, then the alternatives) of every due parcel is tested at
        # once against the particles in the scene and the plates; then each parcel in
        # turn takes its first clear one that misses those taken before it.
        others, other_r = self._positions(active), self.radius[active]
        planned = plan.pos_m[i0:i1] + shift[:, 0]
        n = i1 - i0
        # each planned point overlaps itself: n overlaps when all are clear
        if self._overlaps(planned, radius, np.concatenate([planned, others]),
                          np.concatenate([radius, other_r])).sum() == n and \
                self._clear_of_plates(planned, radius).all():
            self._put(i0, i1, planned, vel, t)
            return
        cand = np.concatenate([plan.pos_m[i0:i1, None], plan.alt_pos_m[i0:i1]], axis=1) + shift
        c = cand.shape[1]
        points, radii = cand.reshape(-1, 3), radius.repeat(c)
        clear = self._clear_of_plates(points, radii)
        if len(others):
            clear &= ~self._overlaps(points, radii, others, other_r).any(axis=1)
        clear = clear.reshape(n, c)
        taken = []
        for k in range(n):
            ok = clear[k]
            if taken:
                picked = cand[np.arange(len(taken)), taken]
                ok = ok & ~self._overlaps(cand[k], radius[k:k + 1], picked, radius[:len(taken)]).any(axis=1)
            if not ok.any():
                wait = t - plan.time_s[i0 + k]
                self.max_release_delay_s = max(self.max_release_delay_s, wait)
                if wait > self.max_release_delay_allowed_s:
                    raise GuardError("feed", t, f"parcel {i0 + k} could not be released for {wait:.3f} s: its "
                                     f"inlet point stays inside a blade or another particle; move the feed "
                                     f"(feed.inlet_gap_m, feed.feed_radius_m) or widen feed.feed_spread_m")
                break
            taken.append(int(ok.argmax()))
        m = len(taken)
        self._put(i0, i0 + m, cand[np.arange(m), taken], vel[:m], t)

    def _put(self, i0: int, i1: int, pos: np.ndarray, vel: np.ndarray, t: float) -> None:
        """Release planned parcels ``i0`` … ``i1 - 1`` at ``pos``, ``vel`` (n, 3) now (``t``)."""
        if i1 <= i0:
            return
        self.max_release_delay_s = max(self.max_release_delay_s, t - self._plan_times[i0])
        try:
            slots = np.array([self.slots.take(d, c) for d, c in self._plan_kinds[i0:i1]])
        except PoolExhausted as exc:
            raise GuardError("pool", t, str(exc)) from None
        self._place(slots, pos, vel, None)
        # Released inside the unit (as inlets are) counts as having been inside, so a parcel
        # thrown off within its first round still has its exit booked.
        which = self._disc_index(self.plan.disc[i0:i1]) if len(self.sides) > 1 else None
        self.was_inside[slots] = ~self._beyond(self._plan_radius[i0:i1], pos, which)[0]
        self.slot_parcel[slots] = np.arange(i0, i1)
        self._active = None
        self.events.feed_time_s[i0:i1] = t
        self.events.state[i0:i1] = ev.ON_UNIT
        self.next_release = i1

    def adopt(self, slot: int, parcel: int, t: float) -> None:
        """Track a body placed by someone else (e.g. the hopper's generator) as ``parcel``."""
        self.slot_parcel[slot] = parcel
        self._active = None
        self.events.feed_time_s[parcel] = t
        self.events.state[parcel] = ev.ON_UNIT

    # -- guards ---------------------------------------------------------------

    def _refresh_watch(self, t: float) -> None:
        """Choose the slots the tunnelling guard watches this round (released and not
        yet exited) and take the round's first look, after this round's releases:
        a parcel is watched from the state it entered in."""
        slots = self.active_slots()
        self._watch = slots[np.isnan(self.events.exit_time_s[self.slot_parcel[slots]])]
        self._look_idx = np.concatenate([self.spin_qpos, self._qpos_xyz[self._watch].ravel()])
        self._look_rows = self._look_q[:, :len(self._look_idx)]
        self._qpos.take(self._look_idx, out=self._look_rows[0])
        self._looks = 1

    def _penetration_guard(self, t: float) -> None:
        """Stop the run on an overlap deeper than ``solver.max_penetration_ratio`` of a
        particle's radius into steel or the ground, or ``solver.max_squeeze_ratio`` of the
        smaller radius between two particles; keep the deepest of each seen so far.

        Called when the deepest contact's ``dist`` (a MuJoCo sensor) says some
        overlap may beat those records: MuJoCo's dist never exceeds the true
        signed distance (tested), so a contact whose -dist is below its record
        times its radius can neither trip the guard nor raise the record, and
        only the others pay for measuring the overlap from the geometry.
        """
        # Only contacts deeper than the trigger (the lower record times the smallest radius)
        # can beat a record. There are few contacts at a time and fewer that deep: plain
        # Python over them beats array calls, each of which costs microseconds right
        # after mj_step has had the caches.
        contact = self.d.contact  # arrays of the ncon contacts
        trigger = self._deep_trigger
        dist = contact.dist.tolist()
        rows = [k for k, d in enumerate(dist) if d < trigger]
        if not rows:
            return
        geom = contact.geom.tolist()
        radius, slot_of = self._geom_radius_list, self._geom_slot_list
        rec_sq, rec_pen = self.max_squeeze_ratio, self.max_penetration_ratio
        pairs, squeezes = [], []
        for (g0, g1), d in ((geom[k], dist[k]) for k in rows):
            squeeze = slot_of[g0] >= 0 and slot_of[g1] >= 0
            if -d > (rec_sq if squeeze else rec_pen) * min(radius[g0], radius[g1]):
                pairs.append((g0, g1))
                squeezes.append(squeeze)
        if not pairs:
            return
        squeeze = np.array(squeezes)
        depth, ratio, part, other = self._penetration(np.array(pairs))
        if squeeze.any():
            self.max_squeeze_ratio = max(self.max_squeeze_ratio, float(ratio[squeeze].max()))
        if not squeeze.all():
            self.max_penetration_ratio = max(self.max_penetration_ratio, float(ratio[~squeeze].max()))
        self._deep_trigger = -min(self.max_penetration_ratio, self.max_squeeze_ratio) * self.r_min
        s = self.config.solver
        limit = np.where(squeeze, s.max_squeeze_ratio, s.max_penetration_ratio)
        k = int(np.argmax(ratio - limit))
        if ratio[k] > limit[k]:
            slot = self.geom_to_slot[part[k]]
            name = "solver.max_squeeze_ratio" if squeeze[k] else "solver.max_penetration_ratio"
            raise GuardError("penetration", t, f"particle {self.slot_parcel[slot]} sank {ratio[k]:.2f} of its "
                             f"radius ({1e3 * depth[k]:.2f} mm) into {self.m.geom(int(other[k])).name} "
                             f"(limit {name} = {limit[k]:g})")

    def _plate_frames(self, model: mujoco.MjModel) -> None:
        """Each watched plate's frame in its disc's rotating frame, from the model at ``qpos0``.

        A plate turns with its disc about the spin axis: a point's coordinates
        along the axis and in the disc plane, turned back by the disc's angle,
        are fixed in the disc (``_in_disc``), and from those one product gives its
        height above every plate's mid-plane. So a look need not copy the
        plates' frames, and a round's looks are judged in a handful of array
        operations whatever the number of looks.
        """
        ref = mujoco.MjData(model)
        mujoco.mj_kinematics(model, ref)
        k, n_steel = len(self.sides), len(self.steel)
        self._axes_t = np.zeros((3, 3 * k))  # (x @ axes_t - axes_off)[3i:3i+3]: along side i's axis and in its plane
        self._axes_off = np.zeros(3 * k)
        self._spin0 = np.zeros(k)
        self._steel_side = np.zeros(n_steel, int)
        self._plates_m3 = np.zeros((n_steel, 3, 3))  # a plate's axes from its disc's fixed coordinates ...
        self._plates_b = np.zeros((n_steel, 3))  # ... local = disc @ m3 + b
        per_side = len(self.steel) // k
        for i, side in enumerate(self.sides):
            jnt = model.joint(f"{side_name(side)}_spin").id
            axis, anchor = ref.xaxis[jnt], ref.xanchor[jnt]
            helper = np.eye(3)[int(np.argmin(np.abs(axis)))]
            e_v = helper - (helper @ axis) * axis
            e_v /= np.linalg.norm(e_v)
            basis = np.stack([axis, e_v, np.cross(axis, e_v)])  # rows
            self._axes_t[:, 3 * i:3 * i + 3] = basis.T
            self._axes_off[3 * i:3 * i + 3] = basis @ anchor
            self._spin0[i] = ref.qpos[self.spin_qpos[i]]
            for j in range(i * per_side, (i + 1) * per_side):
                rot = ref.geom_xmat[self.steel[j]].reshape(3, 3)  # columns: the plate's axes
                self._steel_side[j] = i
                self._plates_m3[j] = basis @ rot
                self._plates_b[j] = (anchor - ref.geom_xpos[self.steel[j]]) @ rot
        # Every plate's axes at once, (sides * 3, G * 3), a block per side:
        # local = disc.reshape(-1, sides * 3) @ plates_m + plates_b; the heights alone are
        # its z columns, plates_mz, less plates_bz.
        self._plates_m = np.zeros((3 * k, n_steel, 3))
        for j, i in enumerate(self._steel_side):
            self._plates_m[3 * i:3 * i + 3, j] = self._plates_m3[j]
        self._plates_mz = self._plates_m[:, :, 2].copy()
        self._plates_bz = -self._plates_b[:, 2]
        self._plates_m = self._plates_m.reshape(3 * k, 3 * n_steel)
        self._plates_b_flat = self._plates_b.ravel()
        # 1 / half extents in the plate plane: a crossing at (x, y) is inside a box's outline
        # when max(|x|, |y|) scaled by them is below 1, inside a disc's when the hypotenuse is
        self._steel_inv_half = 1.0 / self.steel_box[:, :2]

    def _in_disc(self, pos: np.ndarray, spin: np.ndarray) -> np.ndarray:
        """Coordinates of ``pos`` (S, N, 3) fixed in each disc, when the discs' angles are
        ``spin`` (S, sides): along the axis and in the plane turned back to the angle of
        ``qpos0``, (S, N, sides, 3). Plate ``j``'s axes are ``disc[..., _steel_side[j], :] @
        _plates_m3[j] + _plates_b[j]``; its heights, all plates at once, ``disc.reshape(-1,
        sides * 3) @ _plates_mz - _plates_bz``."""
        S, N = pos.shape[:2]
        c = (pos.reshape(S * N, 3) @ self._axes_t - self._axes_off).reshape(S, N, len(self.sides), 3)
        turn = (spin - self._spin0)[:, None, :]
        cos, sin = np.cos(turn), np.sin(turn)
        disc = np.empty_like(c)
        disc[..., 0] = c[..., 0]
        disc[..., 1] = cos * c[..., 1] + sin * c[..., 2]
        disc[..., 2] = cos * c[..., 2] - sin * c[..., 1]
        return disc

    def _tunnel_guard(self) -> None:
        """Judge the round's looks: a centre that changed sides of a steel plate's
        mid-plane between two looks, along a chord that meets the plate inside its
        outline, tunnelled. Side changes are common (a blade's plane sweeps the whole
        face); only they pay for the chord test."""
        n = self._looks
        if len(self._watch) and n > 1:
            looks, k = self._look_rows[:n], len(self.sides)
            pos = looks[:, k:].reshape(n, len(self._watch), 3)
            if not self.free:
                pos = pos + self.pool.park_pos_m[self._watch]
            disc = self._in_disc(pos, looks[:, :k])
            height = disc.reshape(-1, disc.shape[2] * 3) @ self._plates_mz  # above each plate's mid-plane, less its offset
            side = (height > self._plates_bz).reshape(n, len(self._watch), -1)
            flipped = (side[1:] != side[:-1]).ravel().nonzero()[0]
            if len(flipped):
                s, a, g = np.unravel_index(flipped, (n - 1,) + side.shape[1:])
                self._check_crossings(s, a, g, pos, disc)

    def _check_crossings(self, s: np.ndarray, a: np.ndarray, g: np.ndarray, pos: np.ndarray,
                         disc: np.ndarray) -> None:
        """Side changes (K,) between looks ``s`` and ``s + 1`` of watched row ``a`` and plate ``g``;
        ``pos`` (S, N, 3) the watched centres at each look, ``disc`` (S, N, sides, 3) fixed in the discs."""
        K = len(g)
        # the K centres before and after, in every plate's axes; then each in its own plate's
        ends = disc[s + _THIS_AND_NEXT, a].reshape(2 * K, -1) @ self._plates_m + self._plates_b_flat
        ends = ends.reshape(2, K, -1, 3)[:, np.arange(K), g]  # (2, K, 3)
        before, after = ends[0], ends[1]
        frac = before[:, 2] / (before[:, 2] - after[:, 2])
        cross = np.abs(before[:, :2] + frac[:, None] * (after[:, :2] - before[:, :2])) * self._steel_inv_half[g]
        through = (np.where(self.steel_is_box[g], cross.max(axis=1), (cross * cross).sum(axis=1)) < 1.0).nonzero()[0]
        if len(through):
            k = int(through[0])
            slot = self._watch[a[k]]
            t0, every, steps = self._look_clock
            raise GuardError("tunnelling", t0 + self.dt * min((int(s[k]) + 1) * every, steps),
                             f"particle {self.slot_parcel[slot]} (d = {2e3 * self.radius[slot]:.2f} mm) passed "
                             f"through {self.m.geom(self.steel[g[k]]).name} near "
                             f"{np.round(pos[s[k] + 1, a[k]], 4).tolist()} m; "
                             f"lower solver.timestep_s or turn on contact.speculative")

    def _state_guards(self, t: float, slots: np.ndarray, speed2: np.ndarray) -> None:
        # MuJoCo checks qpos, qvel and qacc every step; when it meets a non-finite
        # or huge value it resets the whole state and says so only in a warning
        # counter: never let that pass. (So the state read here is always finite.)
        counts = self._warnings[_UNSTABLE_SLICE].tolist()
        if any(counts):
            warning = _UNSTABLE[[bool(n) for n in counts].index(True)]
            raise GuardError("non_finite", t, f"MuJoCo reset the simulation ({warning.name}, "
                             f"first at step {self.d.warning[warning].lastinfo}); the step "
                             f"{self.dt:g} s is too large for these contacts, or a state was not finite")
        if len(slots):
            worst = int(speed2.argmax())
            if speed2[worst] > self.v_max ** 2:
                raise GuardError("energy", t, f"particle {self.slot_parcel[slots[worst]]} at "
                                 f"{math.sqrt(speed2[worst]):.1f} m/s exceeds the {self.v_max:.1f} m/s "
                                 f"the machine can give")
        if self.d.ncon:  # a few contacts at a time: plain Python beats array calls
            slot_of, unit = self._geom_slot_list, self._unit_geom_list
            touching = [slot for g0, g1 in self.d.contact.geom.tolist()
                        if (unit[g0] or unit[g1]) and (slot := max(slot_of[g0], slot_of[g1])) >= 0]
            first = self.events.first_contact_time_s
            for slot in touching:
                parcel = self.slot_parcel[slot]
                if first[parcel] != first[parcel]:  # NaN: none yet
                    first[parcel] = t

    def _penetration(self, pairs: np.ndarray):
        """True overlap of each contact pair (with at least one particle), from the geometry.

        ``mjContact.dist`` is not the overlap for speculative contacts (they
        report a negative distance before the bodies touch), so the depth is
        recomputed from the sphere centre and the other geom's shape: sphere,
        box, cylinder or plane. Returns (depth_m, depth / particle radius,
        particle geom id, other geom id); of two particles the smaller is the
        particle, the one whose radius scales the ratio.
        """
        # Array methods and ufuncs only, on views made once: this runs when a record
        # falls, right after mj_step, where each Python-level numpy function is slow.
        g0, g1 = pairs[:, 0], pairs[:, 1]
        slot_of, sizes = self.geom_to_slot, self._geom_size
        swap = (slot_of[g0] < 0) | ((slot_of[g1] >= 0) & (sizes[g1, 0] < sizes[g0, 0]))
        part = np.where(swap, g1, g0)
        other = np.where(swap, g0, g1)
        r = sizes[part, 0]
        local = _in_axes(self._geom_xpos[part] - self._geom_xpos[other], self._geom_xmat[other])
        size = sizes[other]
        kind = self._geom_type[other]
        q = np.abs(local) - size
        cyl = kind == mujoco.mjtGeom.mjGEOM_CYLINDER
        if cyl.any():  # a cylinder's radial and axial excess
            q[cyl, 0] = np.hypot(local[cyl, 0], local[cyl, 1]) - size[cyl, 0]
            q[cyl, 1] = np.abs(local[cyl, 2]) - size[cyl, 1]
            q[cyl, 2] = -np.inf
        out = np.maximum(q, 0.0)
        sdf = np.sqrt((out * out).sum(axis=1)) + np.minimum(q.max(axis=1), 0.0)
        sdf = np.where(kind == mujoco.mjtGeom.mjGEOM_PLANE, local[:, 2], sdf)
        sphere = kind == mujoco.mjtGeom.mjGEOM_SPHERE
        depth = np.where(sphere, r + size[:, 0] - np.sqrt((local * local).sum(axis=1)), r - sdf)
        return depth, depth / r, part, other

    # -- bookkeeping ----------------------------------------------------------

    def _blade_frame_velocity(self, which: np.ndarray, pos: np.ndarray, vel: np.ndarray,
                              dt_back: np.ndarray, spin_angle: np.ndarray, spin_rate: np.ndarray) -> np.ndarray:
        """Velocity relative to the blade that threw each particle, in its blade axes.

        ``which`` indexes ``self.sides``; ``pos``, ``vel`` are the state
        ``dt_back`` seconds before the disc had turned to ``spin_angle`` (its
        joint's ``qpos``) at ``spin_rate`` (its ``qvel``). The thrower is the blade just behind the
        particle (blades move toward decreasing φ); a particle may lead its
        blade by its radius and the blade's thickness or trail it slightly as
        it slides off the tip, hence the window of -20° … +340° for the lead.
        """
        sides = self._side_sign[which]
        axes = self.disc_axes[which]
        # In the disc's axes (x' the axis; (x', y', z') has handedness -side) the
        # disc's velocity at r = (a, b, c) is ω (0, c, -b): ω the φ-rate, ~ω_set.
        r = np.einsum("nij,nj->ni", axes, pos - self.centres[which])
        v = np.einsum("nij,nj->ni", axes, vel)
        omega = spin_rate * sides
        vy, vz = v[:, 1] - omega * r[:, 2], v[:, 2] + omega * r[:, 1]
        phi_p = np.arctan2(-r[:, 1], r[:, 2])
        phi_b = (self.blade_phase[None, :] - sides[:, None] * spin_angle[:, None]
                 + (omega * dt_back)[:, None])
        window = math.radians(20.0)
        lead = np.mod(phi_b - phi_p[:, None] + window, 2 * np.pi)
        phi = phi_b[np.arange(len(which)), np.argmin(lead, axis=1)]
        sin, cos = np.sin(phi), np.cos(phi)
        return np.stack([v[:, 0], sin * vz + cos * vy, cos * vz - sin * vy], axis=1)

    def _bookkeeping(self, t: float) -> None:
        slots = self.active_slots()
        pos = self._positions(slots)
        vel = self._velocities(slots)
        speed2 = _dots(vel, vel)
        self._state_guards(t, slots, speed2)
        for dof, sign in self._spin_dof_sign:
            self.disc_speed_error = max(self.disc_speed_error, abs(self._qvel[dof] * sign / self.omega - 1))
        if not len(slots):
            return
        parcels = self.slot_parcel[slots]
        radius = self.radius[slots]
        E = self.events
        # Exit: first check beyond the rim of the parcel's disc, interpolated
        # back to the rim. In the full scene a parcel belongs to the disc it is nearest.
        if len(self.sides) == 1:
            which = None
        elif self.config.run.scene == "full":
            which = np.argmin(np.linalg.norm(pos[:, None] - self.centres[None], axis=2), axis=1)
        else:
            which = self._disc_index(E.disc[parcels])
        beyond, rel_face, r2, height, top = self._beyond(radius, pos, which)
        self.was_inside[slots[~beyond]] = True
        self._kinematic_contacts(t, slots, parcels, vel, r2, height, top)
        # A parcel the unit touched has been inside, even if no round saw it there
        # (struck and flung over the free edge within one round at high speeds).
        been_in = self.was_inside[slots] | ~np.isnan(E.first_contact_time_s[parcels])
        # (index arrays' lengths, not .any(): each kind of numpy call costs ~20 us cold)
        rows = (beyond & np.isnan(E.exit_time_s[parcels]) & been_in).nonzero()[0]
        if len(rows):
            # Booked now, carried back to the rim in _finish_exits for all exits at once:
            # the state it needs, one row per exit.
            ids = parcels[rows]
            E.exit_time_s[ids] = t
            state = np.concatenate([pos, vel, rel_face, self.round_air[slots], self._angvel(slots),
                                    height[:, None], top[:, None]], axis=1)[rows]
            spin = which[rows] if which is not None else np.zeros(len(rows), int)
            self._exits_pending.append((ids, spin, state, self._qpos[self.spin_qpos][spin],
                                        self._qvel[self.spin_dof][spin]))
        done = np.zeros(len(slots), bool)
        # Landing inside MuJoCo (no bounce): a sphere that will touch the
        # ground before the next round lands where its ballistic path meets
        # z = -H + r (drag changes that path by micrometres in one round).
        # None can while the lowest is higher than the fastest allowed fall in a round.
        g = self.config.material.gravity_mps2
        horizon = self._round_s
        fall = self.v_max * horizon + 0.5 * g * horizon ** 2
        if float(pos[:, 2].min()) - self._r_max - self.ground_z > fall + 1e-6:
            rows = ()
        else:
            above = pos[:, 2] - radius - self.ground_z  # the sphere's lowest point above the ground
            vz = vel[:, 2]
            rows = ((above <= 1e-6) | (above + vz * horizon - 0.5 * g * horizon ** 2 <= 0)).nonzero()[0]
        if len(rows):
            ids = parcels[rows]
            h, w = np.maximum(above[rows], 0.0), vel[rows, 2]
            tau = (w + np.sqrt(w * w + 2 * g * h)) / g  # root of h + w·τ - g τ²/2 = 0
            land = pos[rows] + vel[rows] * tau[:, None]
            E.land_time_s[ids] = t + tau
            E.land_pos_m[ids, :2] = land[:, :2]
            E.land_pos_m[ids, 2] = self.ground_z
            E.state[ids] = ev.LANDED
            done[rows] = True
        some_done = bool(len(rows))
        if not self.config.flight.handoff:  # with hand-off nothing stays in MuJoCo that far out
            rows = ((_dots(pos, pos) > LOST_DISTANCE_M ** 2) & ~done).nonzero()[0]
            if len(rows):
                E.state[parcels[rows]] = ev.LOST
                done[rows] = some_done = True
        else:
            away = (speed2 > MIN_HANDOFF_SPEED_MPS ** 2) & ~done
            for centre, reach in self.reach:
                rel = pos - centre
                away &= (_dots(rel, rel) > reach ** 2) & (_dots(rel, vel) > 0)
            rows = away.nonzero()[0]
            if len(rows):
                self.handoff.add(parcels[rows], t, pos[rows], vel[rows], self._angvel(slots[rows]))
                E.state[parcels[rows]] = ev.AIRBORNE
                done[rows] = some_done = True
        if some_done:
            self._park(slots[done])
            self._apply_air(slots[~done], vel[~done])
        else:
            self._apply_air(slots, vel)

    def _finish_exits(self) -> None:
        """Carry the exits booked since the last call back to the rim (or the free edge),
        and give their velocities relative to the blade.

        ``exit_time_s`` holds the round that saw each beyond the rim until then.
        """
        if not self._exits_pending:
            return
        ids, which, state, spin_angle, spin_rate = (np.concatenate(part) for part in zip(*self._exits_pending))
        self._exits_pending.clear()
        E = self.events
        pos, vel, rel_face, air, w = (state[:, k:k + 3] for k in range(0, 15, 3))
        height, top = state[:, 15], state[:, 16]
        normal = self.disc_axes[which, 0]
        v_h = _dots(vel, normal)
        r, v = rel_face, vel - v_h[:, None] * normal
        # Time since |r - v·Δt| = R in the face plane (the most recent root)...
        a = _dots(v, v)
        b = -2 * _dots(r, v)
        c = _dots(r, r) - self.R ** 2
        rim = np.where(c > 0, (-b - np.sqrt(np.maximum(b * b - 4 * a * c, 0))) / (2 * np.maximum(a, 1e-12)), 0)
        # ... and since the height passed the free edge; the earlier crossing is the exit.
        edge = np.where(height > top, (height - top) / np.maximum(v_h, 1e-9), 0)
        dt_back = np.clip(np.maximum(rim, edge), 0, self._round_s)
        # Beyond the rim or the free edge the particle flies under gravity and the air
        # force held over the round: carry its state back to the exit with exactly
        # that (drag takes up to 0.6 m/s off a 1.25 mm sphere in a 4 ms round).
        a = self.gravity + air
        back = dt_back[:, None]
        v = vel - a * back
        p_exit = pos - (vel - 0.5 * a * back) * back
        E.disc[ids] = self._side_sign[which]
        E.exit_time_s[ids] -= dt_back
        E.exit_pos_m[ids] = p_exit
        E.exit_vel_mps[ids] = v
        E.exit_angvel_radps[ids] = w
        E.exit_vel_blade_mps[ids] = self._blade_frame_velocity(which, p_exit, v, dt_back, spin_angle, spin_rate)

    def _disc_index(self, disc: np.ndarray) -> np.ndarray:
        """Index into ``self.sides`` of each parcel's disc (``disc`` +1/-1)."""
        return (disc == -1).astype(int) if len(self.sides) > 1 else np.zeros(len(disc), int)

    def _beyond(self, radius: np.ndarray, pos: np.ndarray, which: np.ndarray | None):
        """Whether each particle (radii ``radius``) has left the unit of disc ``self.sides[which]``
        (None: the scene's one disc): off the rim (its radius in the disc plane passes R) or over
        the blades' free edge (its height above the face passes the blade height plus its
        radius). Returns (beyond, in-plane offset from the disc centre, its square, height,
        the height limit), per particle."""
        if which is None:
            centre, normal = self.centres[0], self.disc_axes[0, 0]
        else:
            centre, normal = self.centres[which], self.disc_axes[which, 0]
        rel = pos - centre
        height = _dots(rel, normal)
        rel_face = rel - height[:, None] * normal
        r2 = _dots(rel_face, rel_face)
        top = self.config.geometry.blade_height_m + radius
        beyond = (r2 > self.R ** 2) | (height > top)
        return beyond, rel_face, r2, height, top

    def _kinematic_contacts(self, t, slots, parcels, vel, r2, height, top) -> None:
        """First contact of parcels the unit struck between two rounds.

        Contacts are read from MuJoCo only at rounds, and a blade strike lasts
        a step or two: a velocity change since the last round of more than
        ``KICK_MPS`` beyond what gravity and the drag held over the round give, by a
        parcel inside the unit's reach (within the rim and the blade height,
        plus 1 cm) marks its first contact at this round.
        """
        dt = t - self.round_time[slots]
        kick = vel - self.round_vel[slots] - (self.gravity + self.round_air[slots]) * dt[:, None]
        near = (r2 < (self.R + 0.01) ** 2) & (height < top + 0.01)
        struck = near & (_dots(kick, kick) > KICK_MPS ** 2)
        fresh = parcels[struck & np.isnan(self.events.first_contact_time_s[parcels])]
        self.events.first_contact_time_s[fresh] = t
        self.round_vel[slots] = vel
        self.round_time[slots] = t

    def _apply_air(self, slots: np.ndarray, vel: np.ndarray) -> None:
        """Drag (and Magnus lift) of the flight model on particles inside MuJoCo, held for one round.

        Held constant over ``guard_interval_steps`` steps (4 ms by default): a
        1.25 mm sphere at 20 m/s (160 m/s² of drag) loses 3 % of its speed in
        that time, so the held drag is off by up to 6 % and its velocity by
        < 0.02 m/s at the round's end; larger spheres far less.
        """
        if not (self.flight.drag or self.flight.magnus) or not len(slots):
            return
        magnus = self.flight.magnus
        a = air_acceleration_from_factors(self.flight, vel, self._drag_k[slots],
                                          self._magnus_c[slots] if magnus else None,
                                          self._angvel(slots) if magnus else None)
        self._xfrc[self.body[slots], :3] = self.mass[slots, None] * a
        self.round_air[slots] = a

    def _record_frame(self, t: float) -> None:
        while self._frame_i < len(self.frame_times) and self.frame_times[self._frame_i] <= t + 1e-12:
            ft = self.frame_times[self._frame_i]
            slots = self.active_slots()
            keep = round(ft, 9) in self.keep_qpos_at
            self.frames.append(Frame(time_s=ft, parcel=self.slot_parcel[slots].copy(),
                                     pos_m=self._positions(slots).copy(),
                                     disc_angle_rad=self.d.qpos[self.spin_qpos].copy(),
                                     qpos=self.d.qpos.copy() if keep else None))
            self._frame_i += 1

    # -- driving --------------------------------------------------------------

    def run_until(self, t_end: float, *, progress=None) -> None:
        """Step until ``data.time >= t_end``; ``progress(t)`` is called every bookkeeping round.

        The events are complete when it returns or raises; during the run (to round
        hooks and ``progress``) ``exit_vel_blade_mps`` of recent exits may still be unset."""
        m, d = self.m, self.d
        n = self.interval
        clock = time.perf_counter
        try:
            while d.time < t_end - 0.5 * self.dt:
                t = d.time
                for hook in self.round_hooks:
                    hook(t)
                self._release(t)
                self._record_frame(t)
                steps = min(n, max(1, int(round((t_end - t) / self.dt))))
                hooks = self.step_hooks
                every = 1 if hooks else self.tunnel_every
                self._refresh_watch(t)
                chunks = [every] * (steps // every) + ([steps % every] if steps % every else [])
                # The looks, inline: this loop is the only per-step cost of the guards.
                # (qpos.take, not np.take: the function's Python wrapper doubles a look's cost)
                take, index, looks = self._qpos.take, self._look_idx, self._look_rows
                sensor, deepest = self._sensordata, self._deepest
                first, wall = self._looks, 0.0
                for row, k in zip(looks[first:first + len(chunks)], chunks):
                    w0 = clock()
                    mujoco.mj_step(m, d, nstep=k)
                    wall += clock() - w0
                    take(index, out=row)
                    if sensor[deepest] < self._deep_trigger:
                        self._penetration_guard(d.time)
                    if hooks:
                        for hook in hooks:
                            hook(d.time)
                self._looks = first + len(chunks)
                self._look_clock = (t, every, steps)
                self.wall_mujoco_s += wall
                self.steps += steps
                self._tunnel_guard()
                self._bookkeeping(d.time)
                if progress is not None:
                    progress(d.time)
        finally:
            self._finish_exits()  # the events are whole however the run ends
        self._record_frame(d.time)

    def finish(self) -> Handoff:
        """Mark parcels still in MuJoCo at the end: on the unit, or in the air near it.

        Those that have left the unit are returned as a :class:`Handoff` at the
        end time, for the flight model to carry to the ground: nothing but air
        acts on them once they are beyond the rim (a blade could in principle
        still catch one within ``flight.handoff_clearance_m`` of the rim, which
        the run's end cannot show). Parcels that have not left stay ON_UNIT.
        """
        slots = self.active_slots()
        parcels = self.slot_parcel[slots]
        airborne = ~np.isnan(self.events.exit_time_s[parcels])
        self.events.state[parcels[airborne]] = ev.AIRBORNE
        self.events.state[parcels[~airborne]] = ev.ON_UNIT
        at_end = Handoff()
        if np.any(airborne):
            rows = slots[airborne]
            at_end.add(parcels[airborne], float(self.d.time), self._positions(rows).copy(),
                       self._velocities(rows).copy(), self._angvel(rows).copy())
        return at_end
