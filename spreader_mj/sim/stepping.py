"""The stepping core: MuJoCo steps, releases from the pool, bookkeeping and guards, composed.

:class:`Stepper` advances one compiled scene. Between MuJoCo steps it releases
planned parcels from the pool (:mod:`spreader_mj.sim.pool`), books each
parcel's events (first contact, exit, hand-off, landing) into the run's
:class:`~spreader_mj.sim.events.Events` table (:mod:`spreader_mj.sim.bookkeeping`),
parks finished bodies back in the pool, and runs the guards that refuse to
produce garbage (:mod:`spreader_mj.sim.guards`: ``non_finite``, ``tunnelling``,
``penetration``, ``energy``, ``pool``, ``feed``). A particle the ``tunnelling``,
``penetration`` or ``energy`` guard finds at fault alone is removed (its body
parked, its parcel booked ``REMOVED``: :class:`~spreader_mj.sim.bookkeeping.Removals`)
and the run goes on; the others stop it.

Terms
-----
*slot*
    One body of the particle pool (:mod:`spreader_mj.sim.pool`); a slot in the
    scene carries one parcel (``slot_parcel``), a parked one none.
*round*
    The ``solver.guard_interval_steps`` MuJoCo steps between two bookkeeping
    passes (4 ms by default). Round hooks, releases and frames run at a
    round's start; the bookkeeping, the ``non_finite`` and ``energy`` guards
    and ``progress`` at its end. Event times have a round's resolution, except
    the exit, carried back to the rim, and landings, extrapolated to the ground.
*look*
    A copy of the disc angles and the centres of the slots the tunnelling guard
    watches (released, not yet exited), taken every step, or every few steps at
    small steps (``TUNNEL_CHECK_S``: a crossing cannot be mistaken for going
    round an edge), together with a read of the deepest contact's distance (a
    MuJoCo sensor; overlaps are measured from the geometry only when it is deep
    enough to matter). A round's looks are checked for tunnelling together at
    its end, naming the time of the crossing.

The exit is the first time a parcel that has been within the rim's sphere
(radius R about its disc centre), or has touched the unit, is found beyond it;
the first contact is the first round at which it touches the unit, or at
which it is found kicked (a velocity change beyond gravity's and the held
drag's) within the unit's reach: a blade strike between two rounds is not
missed.

Hand-off: a particle farther than ``R + flight.handoff_clearance_m`` from every
disc centre (and outside the hopper's reach), moving away from all of them,
faster than 0.5 m/s, can no longer touch the unit; its state goes to the
flight model and its body back to the pool.

Why the step loop is written as it is (plain Python over contacts, ``qpos.take``,
index arrays' lengths rather than ``.any()``): docs/performance_notes.md.
"""

from __future__ import annotations

import bisect
import math
import time
from typing import Callable

import mujoco
import numpy as np

from spreader_mj.sim import events as ev
from spreader_mj.sim import guards
from spreader_mj.machine import frames
from spreader_mj.sim.bookkeeping import (LOST_DISTANCE_M, MIN_HANDOFF_SPEED_MPS, Exits, FrameRecorder, Handoff,
                                         Removals, Unit, struck, time_to_ground, touching_slots)
from spreader_mj.sim.feeding import FeedPlan
from spreader_mj.sim.flight import FlightModel, air_acceleration_from_factors
from spreader_mj.sim.guards import (FEED_BLOCK_PERIODS, TUNNEL_CHECK_S, LocalFailure, PenetrationGuard, PlateFrames,
                                    TunnellingGuard)
from spreader_mj.sim.pool import PoolBodies, PoolExhausted
from spreader_mj.sim.vectors import dots, in_axes
from spreader_mj.machine.model import DEEPEST_CONTACT_SENSOR, Pool, scene_sides, side_name
from spreader_mj.config.params import Config

Hook = Callable[["Stepper", float], None]
"""``hook(stepper, t)``: a round or step hook, given the stepper and the simulated time (s)."""


def _overlaps(points: np.ndarray, radius: np.ndarray, others: np.ndarray, other_r: np.ndarray) -> np.ndarray:
    """(P, A) whether spheres of ``radius`` (P,) at ``points`` (P, 3) overlap those of
    ``other_r`` (A,) at ``others`` (A, 3)."""
    d = points[:, None, :] - others[None]
    return (d * d).sum(axis=2) < (radius[:, None] + other_r[None]) ** 2


class Stepper:
    """Advance one scene with its feed plan; see the module docstring.

    Args:
      model, data: the compiled scene, ``data`` reset to keyframe ``spinning``.
      pool: the scene's pool layout (from :func:`spreader_mj.machine.model.build_spec`).
      config: validated parameters.
      plan: parcels to release (may be empty, e.g. for the hopper scene).
      events: the run's event table, one row per parcel fed (rows 0 … F-1 the plan's,
        :meth:`~spreader_mj.sim.feeding.FeedPlan.event_table`); the stepper fills it in.
        Releases read their parcels' sizes from its ``diameter_m``.
      frame_times: times at which to record a :class:`~spreader_mj.sim.bookkeeping.Frame`.
      keep_qpos_at: times whose frames also keep the full ``qpos`` (renders).

    The interface: :meth:`run_until` and :meth:`finish`; :meth:`positions`,
    :meth:`velocities` and :meth:`active_slots` of the slots in the scene;
    :meth:`adopt` for parcels fed from outside the plan; :meth:`add_round_hook`
    and :meth:`add_step_hook`, whose hooks get the stepper and the time;
    :meth:`keep_near` and :meth:`skip_to` for a feeder with its own geometry
    and clock (the hopper).

    Public state, read between rounds (change it only through the methods):

    - ``m``, ``d``, ``pool``, ``config``, ``plan``, ``events``: as given;
    - ``dt`` the step (s), ``interval`` the steps of a round, ``sides`` the scene's
      discs (+1/-1), ``spin_qpos``, ``spin_dof`` (D,) their joints' qpos and dof addresses;
    - ``slot_parcel`` (P,) the parcel of each slot (-1: parked), ``radius`` (P,) (m),
      ``bodies`` (:class:`~spreader_mj.sim.pool.PoolBodies`), ``reach``;
    - the guards' parts: ``plates`` (:class:`~spreader_mj.sim.guards.PlateFrames`),
      ``penetration``, ``tunnelling``; the discs as the bookkeeping sees them, ``unit``;
    - ``handoff``, ``frames``, and the run's figures ``disc_speed_error``,
      ``max_release_delay_s`` (of ``max_release_delay_allowed_s``), ``max_penetration_ratio``,
      ``max_squeeze_ratio``, ``steps``, ``wall_mujoco_s``; ``removals``
      (:class:`~spreader_mj.sim.bookkeeping.Removals`).
    """

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData, pool: Pool, config: Config,
                 plan: FeedPlan, *, events: ev.Events, frame_times=(), keep_qpos_at=()):
        if len(events) < plan.size:
            raise ValueError(f"events has {len(events)} rows; the plan feeds {plan.size} parcels")
        self.m, self.d, self.pool, self.config, self.plan = model, data, pool, config, plan
        self.events = events
        g = config.geometry
        self.dt = model.opt.timestep
        self.interval = config.solver.guard_interval_steps
        self.tunnel_every = max(1, int(math.floor(TUNNEL_CHECK_S / self.dt + 1e-9)))
        self.sides = scene_sides(config.run.scene)
        self.omega = config.operation.omega_radps
        self.R = g.disc_radius_m
        self.bodies = PoolBodies(model, data, pool)
        self._slots, self.radius = self.bodies.slots, self.bodies.radius
        self._r_max = float(self.radius.max()) if pool.size else 0.0
        self.slot_parcel = np.full(pool.size, -1, int)
        self._active = None
        self._qpos, self._qvel, self._xfrc = data.qpos, data.qvel, data.xfrc_applied
        self._warnings = data.warning.number
        self._sensordata = data.sensordata
        self._deepest = model.sensor_adr[model.sensor(DEEPEST_CONTACT_SENSOR).id]

        centres = np.array([frames.disc_centre(side=s, spacing_m=g.disc_spacing_m) for s in self.sides])
        tilt = math.radians(g.disc_tilt_deg)
        self.unit = Unit(sides=self.sides, centres=centres,
                         axes=np.stack([frames.disc_axes(side=s, tilt_rad=tilt) for s in self.sides]),
                         radius_m=self.R, blade_height_m=g.blade_height_m,
                         blade_phase=2 * np.pi * np.arange(g.blades_per_disc) / g.blades_per_disc)
        self.spin_dof = np.array([model.jnt_dofadr[model.joint(f"{side_name(s)}_spin").id] for s in self.sides])
        self.spin_qpos = np.array([model.jnt_qposadr[model.joint(f"{side_name(s)}_spin").id] for s in self.sides])
        self._spin_dof_sign = list(zip(self.spin_dof.tolist(), self.sides))

        self.plates = PlateFrames(model, sides=self.sides, blades_per_disc=g.blades_per_disc)
        steel = self.plates.steel
        # The steel's frames as MuJoCo keeps them (views: model.build_spec adds a scene's
        # plates and blades one after another).
        first, last = int(steel.min()), int(steel.max()) + 1
        if not np.array_equal(steel, np.arange(first, last)):
            raise ValueError("the discs' plates and blades must be consecutive geoms")
        self._steel_xpos = data.geom_xpos[first:last]
        self._steel_xmat = data.geom_xmat[first:last].reshape(-1, 3, 3)
        unit_geom = np.zeros(model.ngeom, bool)
        unit_geom[steel] = True
        self._unit_geom_list, self._geom_slot_list = unit_geom.tolist(), self.bodies.geom_to_slot.tolist()
        self.penetration = PenetrationGuard(model, data, geom_to_slot=self.bodies.geom_to_slot,
                                            max_penetration_ratio=config.solver.max_penetration_ratio,
                                            max_squeeze_ratio=config.solver.max_squeeze_ratio)
        self.tunnelling = TunnellingGuard(self.plates, spin_qpos=self.spin_qpos, qpos_xyz=self.bodies.qpos_xyz,
                                          park_pos_m=None if self.bodies.free else pool.park_pos_m,
                                          radius=self.radius, dt=self.dt,
                                          max_looks=self.interval + 1,  # a look per step, plus the round's first
                                          speculative=config.contact.speculative)
        self.removals = Removals(events, max_fraction=config.solver.max_removed_mass_fraction)

        # Per slot: been inside the unit; velocity, held air acceleration and time at the last round
        self.was_inside = np.zeros(pool.size, bool)
        self.round_vel = np.zeros((pool.size, 3))
        self.round_air = np.zeros((pool.size, 3))
        self.round_time = np.zeros(pool.size)
        self.reach = [(c, self.R + config.flight.handoff_clearance_m) for c in centres]
        """(centre (3,) m, distance m) within which nothing is handed off: the discs', and :meth:`keep_near`'s."""
        # Parcels fed without a disc (the hopper's: events.disc 0) belong to the disc they are nearest.
        self._nearest_disc = len(self.sides) > 1 and not events.disc[:len(events)].any()

        self._v_machine = (2.5 * self.omega * self.R
                           + math.sqrt(2 * config.material.gravity_mps2 * (g.disc_height_m + 2.0)) + 5.0)
        self.v_max = self._v_machine + float(np.linalg.norm(config.feed.inlet_velocity_mps))
        """The energy guard's bound (m/s): 2.5·ω·R (a rebound off the blade tip at e = 1 gives
        2ωR), plus free fall from the hopper, plus the fastest release or placed speed."""
        self.max_release_delay_allowed_s = FEED_BLOCK_PERIODS * 2 * math.pi / (g.blades_per_disc * self.omega) + 0.01
        self.ground_z = -g.disc_height_m
        self.flight = FlightModel.from_config(config)
        rho = config.material.particle_density_kgpm3
        self._drag_k = self.flight.drag_factor(pool.diameter_m, rho)[:, None]  # (pool, 1)
        self._magnus_c = np.broadcast_to(self.flight.magnus_factor(rho), (pool.size, 1))
        self.gravity = np.array([0.0, 0.0, -config.material.gravity_mps2])

        self.next_release = 0
        self._plan_times = plan.time_s.tolist()
        self._plan_kinds = list(zip(plan.disc.tolist(), plan.size_class.tolist()))  # what PoolSlots.take asks
        # What a release needs of each planned parcel, worked out once for the plan: its
        # disc, radius, and how long it may be advanced (half its way to the face).
        which = self.unit.disc_index(plan.disc)
        normal = self.unit.axes[which, 0]
        self._plan_radius = events.diameter_m[:plan.size] / 2
        gap = dots(plan.pos_m - centres[which], normal) - self._plan_radius
        approach = np.maximum(-dots(plan.vel_mps, normal), 1e-9)
        self._plan_advance_s = 0.5 * np.maximum(gap, 0.0) / approach
        self._round_s = self.interval * self.dt
        if plan.size:  # a released parcel enters at most one round of free fall faster than planned
            speed = math.sqrt(float(dots(plan.vel_mps, plan.vel_mps).max()))
            self.v_max = max(self.v_max, self._v_machine + speed + config.material.gravity_mps2 * self._round_s)
        self.handoff = Handoff()
        self.exits = Exits()
        self.recorder = FrameRecorder(frame_times, keep_qpos_at)
        self.frames = self.recorder.frames
        self.disc_speed_error = 0.0
        self.max_release_delay_s = 0.0
        self.steps = 0
        self.wall_mujoco_s = 0.0
        self._round_hooks: list[Hook] = []
        self._step_hooks: list[Hook] = []

    # -- public interface -----------------------------------------------------

    @property
    def max_penetration_ratio(self) -> float:
        """Deepest overlap into steel or the ground so far, over the particle's radius."""
        return self.penetration.max_penetration_ratio

    @property
    def max_squeeze_ratio(self) -> float:
        """Deepest overlap between two particles so far, over the smaller radius."""
        return self.penetration.max_squeeze_ratio

    def positions(self, slots: np.ndarray) -> np.ndarray:
        """(n, 3) world positions (m) of slots ``slots`` (n,)."""
        return self.bodies.positions(slots)

    def velocities(self, slots: np.ndarray) -> np.ndarray:
        """(n, 3) world velocities (m/s) of slots ``slots`` (n,)."""
        return self.bodies.velocities(slots)

    def active_slots(self) -> np.ndarray:
        """(A,) the slots in the scene, ascending (kept until a release or a park changes them)."""
        if self._active is None:
            self._active = (self.slot_parcel >= 0).nonzero()[0]
        return self._active

    def add_round_hook(self, hook: Hook) -> None:
        """Run ``hook(stepper, t)`` at the start of every round, before the releases (the full
        scene's hopper, :mod:`spreader_mj.sim.hopper`, drives its fill, baffle and outlet from here)."""
        self._round_hooks.append(hook)

    def add_step_hook(self, hook: Hook) -> None:
        """Run ``hook(stepper, t)`` after every single MuJoCo step (observers, such as
        :func:`spreader_mj.study.accuracy.run_particle`'s recorder); while there are any, the
        core steps one step at a time and the tunnelling guard looks every step."""
        self._step_hooks.append(hook)

    def adopt(self, parcel: int, *, pos, vel, angvel=(0.0, 0.0, 0.0), size_class: int, feed_time_s: float) -> int:
        """Put ``parcel`` (a row of ``events`` the plan does not release: the hopper's, a test's)
        into the scene now, in the state ``pos`` (3,) m, ``vel`` (3,) m/s, ``angvel`` (3,) rad/s
        (world frame), and book its events from here on as for a released one.

        It takes a free pool body of ``size_class`` for its disc (``events.disc``; 0: either)
        and returns that slot; its ``feed_time_s`` (s) is recorded as given (the hopper's
        parcels were fed when they left the hopper). Raises :class:`~spreader_mj.sim.guards.GuardError`
        ``pool`` when no body is free.
        """
        t = self.d.time
        try:
            slot = self._slots.take(int(self.events.disc[parcel]), size_class)
        except PoolExhausted as exc:
            raise guards.pool_guard(t, exc) from None
        # A particle brings its own energy: the bound covers it plus the machine's.
        self.v_max = max(self.v_max, self._v_machine + float(np.linalg.norm(vel)))
        self._place(np.array([slot]), np.reshape(pos, (1, 3)), np.reshape(vel, (1, 3)), np.reshape(angvel, (1, 3)))
        self.slot_parcel[slot] = parcel
        self._active = None
        self.events.feed_time_s[parcel] = feed_time_s
        self.events.state[parcel] = ev.ON_UNIT
        return slot

    def keep_near(self, centre_m, radius_m: float) -> None:
        """Something a particle could still hit lies within ``radius_m`` (m) of ``centre_m`` (3,)
        (the full scene's hopper: :meth:`~spreader_mj.sim.hopper.HopperRun.start`): no hand-off
        nearer than ``flight.handoff_clearance_m`` beyond it."""
        self.reach.append((np.asarray(centre_m, float), radius_m + self.config.flight.handoff_clearance_m))

    def skip_to(self, t: float) -> None:
        """Move the clock on to ``t`` (s) without stepping while no parcel is in the scene: the
        discs turn on at their rates, nothing else moves (the full scene while its hopper fills)."""
        if len(self.active_slots()):
            raise ValueError(f"skip_to({t:g}): {len(self.active_slots())} parcels are in the scene")
        d = self.d
        for q, dof in zip(self.spin_qpos, self.spin_dof):
            d.qpos[q] = math.remainder(d.qpos[q] + d.qvel[dof] * (t - d.time), 2 * math.pi)
        d.time = t
        mujoco.mj_forward(self.m, d)

    def run_until(self, t_end: float, *, progress=None) -> None:
        """Step until ``data.time >= t_end``; ``progress(t)`` is called every round.

        The events are complete when it returns or raises; during the run (to round
        hooks and ``progress``) ``exit_vel_blade_mps`` of recent exits may still be unset."""
        m, d = self.m, self.d
        n = self.interval
        clock = time.perf_counter
        tunnelling, penetration = self.tunnelling, self.penetration
        try:
            while d.time < t_end - 0.5 * self.dt:
                t = d.time
                for hook in self._round_hooks:
                    hook(self, t)
                self._release(t)
                self._record_frames(t)
                steps = min(n, max(1, int(round((t_end - t) / self.dt))))
                hooks = self._step_hooks
                every = 1 if hooks else self.tunnel_every
                slots = self.active_slots()
                tunnelling.begin_round(self._qpos, slots[np.isnan(self.events.exit_time_s[self.slot_parcel[slots]])])
                chunks = [every] * (steps // every) + ([steps % every] if steps % every else [])
                # The looks, inline: this loop is the only per-step cost of the guards
                # (qpos.take, not np.take: docs/performance_notes.md).
                take, index, looks = self._qpos.take, tunnelling.look_index, tunnelling.look_rows
                sensor, deepest = self._sensordata, self._deepest
                first, wall = tunnelling.looks, 0.0
                for row, k in zip(looks[first:first + len(chunks)], chunks):
                    w0 = clock()
                    mujoco.mj_step(m, d, nstep=k)
                    wall += clock() - w0
                    take(index, out=row)
                    if sensor[deepest] < penetration.trigger:
                        failure = penetration.check(d.time, self.slot_parcel)
                        if failure is not None:
                            self._remove(failure)
                    if hooks:
                        for hook in hooks:
                            hook(self, d.time)
                tunnelling.looks = first + len(chunks)
                tunnelling.clock = (t, every, steps)
                self.wall_mujoco_s += wall
                self.steps += steps
                failure = tunnelling.check(self.slot_parcel, m)
                if failure is not None:
                    self._remove(failure)
                self._bookkeeping(d.time)
                if progress is not None:
                    progress(d.time)
        finally:
            # the events are whole however the run ends
            self.exits.finish(self.events, self.unit, gravity=self.gravity, round_s=self._round_s)
        self._record_frames(d.time)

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
            at_end.add(parcels[airborne], float(self.d.time), self.bodies.positions(rows).copy(),
                       self.bodies.velocities(rows).copy(), self.bodies.angular_velocities(rows).copy())
        return at_end

    # -- the pool -------------------------------------------------------------

    def _place(self, slots: np.ndarray, pos: np.ndarray, vel: np.ndarray, angvel: np.ndarray | None) -> None:
        """Put pool bodies ``slots`` (n,) in the scene: ``pos``, ``vel``, ``angvel`` (n, 3) or None (at rest).
        The energy bound ``v_max`` must already cover ``vel``."""
        self.round_vel[slots] = vel
        self.round_air[slots] = 0.0
        self.round_time[slots] = self.d.time
        self.bodies.place(slots, pos, vel, angvel)

    def _remove(self, failure: LocalFailure) -> None:
        """Take the particles of ``failure`` out of the scene and book their removal; raises
        :class:`~spreader_mj.sim.guards.GuardError` once removals pass their limit."""
        slots = failure.slots
        pos = self.bodies.positions(slots) if failure.pos_m is None else failure.pos_m
        speed = failure.speed_mps
        if speed is None:
            vel = self.bodies.velocities(slots)
            speed = np.sqrt(dots(vel, vel))
        parcels = self.slot_parcel[slots]
        self._park(slots)
        self.removals.book(self.events, parcels, failure, pos, speed)

    def _park(self, slots: np.ndarray) -> None:
        self.bodies.park(slots)
        self.slot_parcel[slots] = -1
        self._active = None
        self.was_inside[slots] = False

    # -- releases -------------------------------------------------------------

    def _clear_of_plates(self, points: np.ndarray, radius: np.ndarray) -> np.ndarray:
        """(P,) whether spheres of ``radius`` (P,) at ``points`` (P, 3) keep clear of every plate.

        The clearance covers how far a blade sweeps in one step at the release
        point, so a parcel is never released inside a blade (a blade that
        reaches it later is an ordinary collision).
        """
        local = in_axes(points[:, None, :] - self._steel_xpos, self._steel_xmat)  # (P, G, 3)
        out = np.maximum(np.abs(local) - self.plates.half, 0.0)
        to_centre = points[:, None, :] - self.unit.centres[None]
        reach = radius + self.omega * self.dt * np.sqrt((to_centre * to_centre).sum(axis=2).min(axis=1))
        return ((out * out).sum(axis=2) > (reach * reach)[:, None]).all(axis=1)  # squared distances to the plates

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
        others, other_r = self.bodies.positions(active), self.radius[active]
        planned = plan.pos_m[i0:i1] + shift[:, 0]
        n = i1 - i0
        # each planned point overlaps itself: n overlaps when all are clear
        if _overlaps(planned, radius, np.concatenate([planned, others]),
                     np.concatenate([radius, other_r])).sum() == n and \
                self._clear_of_plates(planned, radius).all():
            self._put(i0, i1, planned, vel, t)
            return
        cand = np.concatenate([plan.pos_m[i0:i1, None], plan.alt_pos_m[i0:i1]], axis=1) + shift
        c = cand.shape[1]
        points, radii = cand.reshape(-1, 3), radius.repeat(c)
        clear = self._clear_of_plates(points, radii)
        if len(others):
            clear &= ~_overlaps(points, radii, others, other_r).any(axis=1)
        clear = clear.reshape(n, c)
        taken = []
        for k in range(n):
            ok = clear[k]
            if taken:
                picked = cand[np.arange(len(taken)), taken]
                ok = ok & ~_overlaps(cand[k], radius[k:k + 1], picked, radius[:len(taken)]).any(axis=1)
            if not ok.any():
                wait = t - plan.time_s[i0 + k]
                self.max_release_delay_s = max(self.max_release_delay_s, wait)
                guards.check_feed_wait(t, i0 + k, wait, self.max_release_delay_allowed_s)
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
            slots = np.array([self._slots.take(d, c) for d, c in self._plan_kinds[i0:i1]])
        except PoolExhausted as exc:
            raise guards.pool_guard(t, exc) from None
        self._place(slots, pos, vel, None)
        # Released inside the unit (as inlets are) counts as having been inside, so a parcel
        # thrown off within its first round still has its exit booked.
        which = self.unit.disc_index(self.plan.disc[i0:i1]) if len(self.sides) > 1 else None
        self.was_inside[slots] = ~self.unit.beyond(self._plan_radius[i0:i1], pos, which)[0]
        self.slot_parcel[slots] = np.arange(i0, i1)
        self._active = None
        self.events.feed_time_s[i0:i1] = t
        self.events.state[i0:i1] = ev.ON_UNIT
        self.next_release = i1

    # -- bookkeeping ----------------------------------------------------------

    def _bookkeeping(self, t: float) -> None:
        slots = self.active_slots()
        pos = self.bodies.positions(slots)
        vel = self.bodies.velocities(slots)
        speed2 = dots(vel, vel)
        guards.check_stable(t, self.d, self._warnings, self.dt)
        failure = guards.check_speeds(t, speed2, slots, self.slot_parcel, self.v_max)
        if failure is not None:
            self._remove(failure)
            kept = self.slot_parcel[slots] >= 0  # the removed slots are parked now
            slots, pos, vel, speed2 = slots[kept], pos[kept], vel[kept], speed2[kept]
        E = self.events
        if self.d.ncon:
            first = E.first_contact_time_s
            for slot in touching_slots(self.d.contact.geom.tolist(), self._geom_slot_list, self._unit_geom_list):
                parcel = self.slot_parcel[slot]
                # NaN: none yet; -1: removed since MuJoCo found the contact
                if parcel >= 0 and first[parcel] != first[parcel]:
                    first[parcel] = t
        for dof, sign in self._spin_dof_sign:
            self.disc_speed_error = max(self.disc_speed_error, abs(self._qvel[dof] * sign / self.omega - 1))
        if not len(slots):
            return
        parcels = self.slot_parcel[slots]
        radius = self.radius[slots]
        # Exit: first check beyond the rim of the parcel's disc, interpolated
        # back to the rim. In the full scene a parcel belongs to the disc it is nearest.
        if len(self.sides) == 1:
            which = None
        elif self._nearest_disc:
            which = np.argmin(np.linalg.norm(pos[:, None] - self.unit.centres[None], axis=2), axis=1)
        else:
            which = self.unit.disc_index(E.disc[parcels])
        beyond, rel_face, r2, height, top = self.unit.beyond(radius, pos, which)
        self.was_inside[slots[~beyond]] = True
        # First contact of parcels the unit struck between two rounds
        dt = t - self.round_time[slots]
        kick = vel - self.round_vel[slots] - (self.gravity + self.round_air[slots]) * dt[:, None]
        fresh = parcels[struck(kick, r2, height, top, self.R) & np.isnan(E.first_contact_time_s[parcels])]
        E.first_contact_time_s[fresh] = t
        self.round_vel[slots] = vel
        self.round_time[slots] = t
        # A parcel the unit touched has been inside, even if no round saw it there
        # (struck and flung over the free edge within one round at high speeds).
        been_in = self.was_inside[slots] | ~np.isnan(E.first_contact_time_s[parcels])
        # (index arrays' lengths, not .any(), here and below: docs/performance_notes.md)
        rows = (beyond & np.isnan(E.exit_time_s[parcels]) & been_in).nonzero()[0]
        if len(rows):
            # Booked now, carried back to the rim by self.exits for all exits at once
            ids = parcels[rows]
            E.exit_time_s[ids] = t
            state = np.concatenate([pos, vel, rel_face, self.round_air[slots], self.bodies.angular_velocities(slots),
                                    height[:, None], top[:, None]], axis=1)[rows]
            spin = which[rows] if which is not None else np.zeros(len(rows), int)
            self.exits.book(ids, spin, state, self._qpos[self.spin_qpos][spin], self._qvel[self.spin_dof][spin])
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
            t_fall = time_to_ground(above[rows], vel[rows, 2], g)
            land = pos[rows] + vel[rows] * t_fall[:, None]
            E.land_time_s[ids] = t + t_fall
            E.land_pos_m[ids, :2] = land[:, :2]
            E.land_pos_m[ids, 2] = self.ground_z
            E.state[ids] = ev.LANDED
            done[rows] = True
        some_done = bool(len(rows))
        if not self.config.flight.handoff:  # with hand-off nothing stays in MuJoCo that far out
            rows = ((dots(pos, pos) > LOST_DISTANCE_M ** 2) & ~done).nonzero()[0]
            if len(rows):
                E.state[parcels[rows]] = ev.LOST
                done[rows] = some_done = True
        else:
            away = (speed2 > MIN_HANDOFF_SPEED_MPS ** 2) & ~done
            for centre, reach in self.reach:
                rel = pos - centre
                away &= (dots(rel, rel) > reach ** 2) & (dots(rel, vel) > 0)
            rows = away.nonzero()[0]
            if len(rows):
                self.handoff.add(parcels[rows], t, pos[rows], vel[rows], self.bodies.angular_velocities(slots[rows]))
                E.state[parcels[rows]] = ev.AIRBORNE
                done[rows] = some_done = True
        if some_done:
            self._park(slots[done])
            self._apply_air(slots[~done], vel[~done])
        else:
            self._apply_air(slots, vel)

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
                                          self.bodies.angular_velocities(slots) if magnus else None)
        self._xfrc[self.bodies.body[slots], :3] = self.bodies.mass[slots, None] * a
        self.round_air[slots] = a

    def _record_frames(self, t: float) -> None:
        recorder = self.recorder
        while recorder.due(t):
            slots = self.active_slots()
            recorder.add(self.slot_parcel[slots], self.bodies.positions(slots), self._qpos[self.spin_qpos], self._qpos)
