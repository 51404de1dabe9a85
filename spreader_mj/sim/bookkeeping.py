"""What the stepping core records of each parcel: contacts, exits, landings, hand-offs and frames.

Every *round* (see :mod:`spreader_mj.sim.stepping`) the stepper reads the state
of the slots in the scene and books, into the run's
:class:`~spreader_mj.sim.events.Events` table:

* the **first contact**: the first round at which the parcel touches the unit
  (:func:`touching_slots`), or at which it is found kicked within the unit's
  reach (:func:`struck`);
* the **exit**: the first round that finds a parcel that has been inside the
  unit beyond it (:meth:`Unit.beyond`), carried back to the rim or the free
  edge later, for all exits at once (:class:`Exits`);
* the **landing** inside MuJoCo, extrapolated to the ground (:func:`landing_times`);
* the **hand-off** of a particle that can no longer touch the unit to the
  flight model (:class:`Handoff`);
* the **frames** recorded for recordings and renders (:class:`FrameRecorder`);
* the **removals** of parcels a guard found at fault alone
  (:class:`~spreader_mj.sim.guards.LocalFailure`), and the stop once they pass
  their share of the feed (:class:`Removals`).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from spreader_mj.sim import events as ev
from spreader_mj.sim.guards import GuardError, LocalFailure
from spreader_mj.sim.vectors import dots

KICK_MPS = 0.5
"""A velocity change since the last round this much beyond gravity's and the held drag's
is a strike (first contact) when it happens within the unit's reach."""
MIN_HANDOFF_SPEED_MPS = 0.5
"""Slower particles stay in MuJoCo (they may still roll back onto the unit)."""
LOST_DISTANCE_M = 200.0
"""Without hand-off, a particle this far from the origin is lost."""


@dataclasses.dataclass(frozen=True)
class Unit:
    """The throwing unit's discs as the bookkeeping sees them.

    Attributes (D = number of discs in the scene):
      sides: (D,) +1/-1 of each disc.
      centres: (D, 3) disc centres (m, world).
      axes: (D, 3, 3) rows x′ (the disc's axis, the face normal), y′, z′ of each disc (world).
      radius_m: the disc radius R.
      blade_height_m: the blades' height above the face.
      blade_phase: (blades,) each blade's angle on its disc (rad).
      side_sign: ``sides`` as an array.
    """

    sides: tuple[int, ...]
    centres: np.ndarray
    axes: np.ndarray
    radius_m: float
    blade_height_m: float
    blade_phase: np.ndarray
    side_sign: np.ndarray = dataclasses.field(init=False)

    def __post_init__(self):
        object.__setattr__(self, "side_sign", np.asarray(self.sides))

    def disc_index(self, disc: np.ndarray) -> np.ndarray:
        """Index into ``sides`` of each parcel's disc (``disc`` +1/-1), (n,)."""
        return (disc == -1).astype(int) if len(self.sides) > 1 else np.zeros(len(disc), int)

    def beyond(self, radius: np.ndarray, pos: np.ndarray, which: np.ndarray | None):
        """Whether each particle (radii ``radius`` (n,), centres ``pos`` (n, 3)) has left the unit
        of disc ``sides[which]`` (None: the scene's one disc): off the rim (its radius in the disc
        plane passes R) or over the blades' free edge (its height above the face passes the blade
        height plus its radius). Returns (beyond, in-plane offset from the disc centre (n, 3), its
        square, height, the height limit), per particle."""
        if which is None:
            centre, normal = self.centres[0], self.axes[0, 0]
        else:
            centre, normal = self.centres[which], self.axes[which, 0]
        rel = pos - centre
        height = dots(rel, normal)
        rel_face = rel - height[:, None] * normal
        r2 = dots(rel_face, rel_face)
        top = self.blade_height_m + radius
        beyond = (r2 > self.radius_m ** 2) | (height > top)
        return beyond, rel_face, r2, height, top

    def blade_frame_velocity(self, which: np.ndarray, pos: np.ndarray, vel: np.ndarray, dt_back: np.ndarray,
                             spin_angle: np.ndarray, spin_rate: np.ndarray) -> np.ndarray:
        """Velocity relative to the blade that threw each particle, in its blade axes, (n, 3).

        ``which`` (n,) indexes ``sides``; ``pos``, ``vel`` (n, 3) are the state
        ``dt_back`` seconds before the disc had turned to ``spin_angle`` (its
        joint's ``qpos``) at ``spin_rate`` (its ``qvel``). The thrower is the blade just behind the
        particle (blades move toward decreasing φ); a particle may lead its
        blade by its radius and the blade's thickness or trail it slightly as
        it slides off the tip, hence the window of -20° … +340° for the lead.
        """
        sides = self.side_sign[which]
        axes = self.axes[which]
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


class Exits:
    """Exits booked at rounds, carried back to the rim (or the free edge) in one go.

    :meth:`book` stores, per exit, the state of the round that saw it beyond
    the rim (``exit_time_s`` holds that round's time until :meth:`finish`).
    """

    STATE_COLUMNS = 17
    """Columns of a booked state: pos, vel, in-plane offset, held air acceleration, angular
    velocity (3 each), height above the face, height limit."""

    def __init__(self):
        self._pending: list = []

    def book(self, ids: np.ndarray, which: np.ndarray, state: np.ndarray, spin_angle: np.ndarray,
             spin_rate: np.ndarray) -> None:
        """Exits of parcels ``ids`` (n,) off discs ``which`` (n,): ``state`` (n, 17) at the round,
        the disc's angle (rad) and rate (rad/s, its joint's qvel) then (n,)."""
        self._pending.append((ids, which, state, spin_angle, spin_rate))

    def finish(self, events: ev.Events, unit: Unit, *, gravity: np.ndarray, round_s: float) -> None:
        """Carry the exits booked since the last call back to the rim (or the free edge), write
        them into ``events`` and give their velocities relative to the blade."""
        if not self._pending:
            return
        ids, which, state, spin_angle, spin_rate = (np.concatenate(part) for part in zip(*self._pending))
        self._pending.clear()
        E = events
        pos, vel, rel_face, air, w = (state[:, k:k + 3] for k in range(0, 15, 3))
        height, top = state[:, 15], state[:, 16]
        normal = unit.axes[which, 0]
        v_h = dots(vel, normal)
        r, v = rel_face, vel - v_h[:, None] * normal
        # Time since |r - v·Δt| = R in the face plane (the most recent root)...
        a = dots(v, v)
        b = -2 * dots(r, v)
        c = dots(r, r) - unit.radius_m ** 2
        rim = np.where(c > 0, (-b - np.sqrt(np.maximum(b * b - 4 * a * c, 0))) / (2 * np.maximum(a, 1e-12)), 0)
        # ... and since the height passed the free edge; the earlier crossing is the exit.
        edge = np.where(height > top, (height - top) / np.maximum(v_h, 1e-9), 0)
        dt_back = np.clip(np.maximum(rim, edge), 0, round_s)
        # Beyond the rim or the free edge the particle flies under gravity and the air
        # force held over the round: carry its state back to the exit with exactly
        # that (drag takes up to 0.6 m/s off a 1.25 mm sphere in a 4 ms round).
        a = gravity + air
        back = dt_back[:, None]
        v = vel - a * back
        p_exit = pos - (vel - 0.5 * a * back) * back
        E.disc[ids] = unit.side_sign[which]
        E.exit_time_s[ids] -= dt_back
        E.exit_pos_m[ids] = p_exit
        E.exit_vel_mps[ids] = v
        E.exit_angvel_radps[ids] = w
        E.exit_vel_blade_mps[ids] = unit.blade_frame_velocity(which, p_exit, v, dt_back, spin_angle, spin_rate)


class Removals:
    """Parcels removed by a guard whose failure was theirs alone, and the limit on them.

    A removal is booked in the events (state ``REMOVED``, ``removal_reason``,
    ``removal_time_s``, ``removal_pos_m``, ``removal_speed_mps``) before the
    limit is checked, so a run that stops on it still shows every removal.

    Args:
      events: the run's event table; the limit is ``max_fraction`` of the mass of all
        its rows, the feed the whole run is to release (known from the start, so an early
        removal is weighed against the run, not against the few parcels fed by then).
      max_fraction: ``solver.max_removed_mass_fraction``.
    """

    def __init__(self, events: ev.Events, *, max_fraction: float):
        self.max_fraction = max_fraction
        self.feed_kg = float(np.nansum(events.mass_kg))
        self.count = 0
        self.mass_kg = 0.0

    def book(self, events: ev.Events, parcels: np.ndarray, failure: LocalFailure, pos: np.ndarray,
             speed: np.ndarray) -> None:
        """Book the removal of ``parcels`` (n,), the parcels of ``failure.slots``, at ``pos``
        (n, 3) m and ``speed`` (n,) m/s, into ``events``; raise :class:`GuardError` with the
        guard's diagnosis once the removed mass exceeds the limit (an unknown mass counts as
        exceeding it)."""
        events.state[parcels] = ev.REMOVED
        events.removal_reason[parcels] = failure.reason
        events.removal_time_s[parcels] = failure.time_s
        events.removal_pos_m[parcels] = pos
        events.removal_speed_mps[parcels] = speed
        self.count += len(parcels)
        self.mass_kg += float(events.mass_kg[parcels].sum())
        if not self.mass_kg <= self.max_fraction * self.feed_kg:
            raise GuardError(failure.guard, float(np.min(failure.time_s)),
                             f"{failure.detail}; {self.count} parcel(s) removed ({self.mass_kg:.3g} kg) exceed "
                             f"solver.max_removed_mass_fraction = {self.max_fraction:g} of the run's feed "
                             f"({self.feed_kg:.3g} kg)")


def touching_slots(contact_geoms: list, slot_of: list, unit_geom: list) -> list:
    """Slots of the particles in MuJoCo contacts (``contact_geoms``, pairs of geom ids) with the
    unit: ``slot_of`` the slot of each geom (-1 none), ``unit_geom`` whether a geom is the
    unit's steel. Plain Python lists: a few contacts at a time (docs/performance_notes.md)."""
    return [slot for g0, g1 in contact_geoms
            if (unit_geom[g0] or unit_geom[g1]) and (slot := max(slot_of[g0], slot_of[g1])) >= 0]


def struck(kick: np.ndarray, r2: np.ndarray, height: np.ndarray, top: np.ndarray, radius_m: float) -> np.ndarray:
    """(n,) whether a particle was struck between two rounds: its velocity change ``kick``
    (n, 3) beyond what gravity and the held drag give exceeds ``KICK_MPS`` inside the unit's
    reach (within the rim ``radius_m``, squared in-plane radius ``r2``, and the blade height,
    ``height`` below ``top``, plus 1 cm). Contacts are read from MuJoCo only at rounds, and a
    blade strike lasts a step or two."""
    near = (r2 < (radius_m + 0.01) ** 2) & (height < top + 0.01)
    return near & (dots(kick, kick) > KICK_MPS ** 2)


def time_to_ground(above: np.ndarray, vz: np.ndarray, g: float) -> np.ndarray:
    """Time (s) for a sphere whose lowest point is ``above`` (n,) metres over the ground,
    rising at ``vz`` (n,) m/s, to touch it under gravity ``g``: the root of
    h + w·t - g t²/2 = 0."""
    h, w = np.maximum(above, 0.0), vz
    return (w + np.sqrt(w * w + 2 * g * h)) / g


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
    """Particles inside MuJoCo at one recorded time (for recordings and renders).

    ``parcel`` (n,) and ``pos_m`` (n, 3) of each; ``disc_angle_rad`` (D,) the discs'
    joint angles; ``qpos`` the whole state where kept."""

    time_s: float
    parcel: np.ndarray
    pos_m: np.ndarray
    disc_angle_rad: np.ndarray
    qpos: np.ndarray | None = None


class FrameRecorder:
    """Frames at the given times (s); those at ``keep_qpos_at`` also keep the full ``qpos``."""

    def __init__(self, frame_times=(), keep_qpos_at=()):
        self.frames: list[Frame] = []
        self.times = sorted(float(t) for t in frame_times)
        self.keep_qpos_at = {round(float(t), 9) for t in keep_qpos_at}
        self._next = 0

    def due(self, t: float) -> bool:
        """Whether a frame is due by ``t``."""
        return self._next < len(self.times) and self.times[self._next] <= t + 1e-12

    def add(self, parcel: np.ndarray, pos: np.ndarray, disc_angles: np.ndarray, qpos: np.ndarray) -> None:
        """Record the next due frame (copies of the arrays given)."""
        ft = self.times[self._next]
        keep = round(ft, 9) in self.keep_qpos_at
        self.frames.append(Frame(time_s=ft, parcel=parcel.copy(), pos_m=pos.copy(), disc_angle_rad=disc_angles.copy(),
                                 qpos=qpos.copy() if keep else None))
        self._next += 1
